"""Tests of service.photogrammetry.similarity3d.

References: pycolmap.estimate_sim3d (Umeyama in Eigen), scipy.optimize.least_squares on the
same weighted residual with scipy's own rotation vectors, closed-form known values, seeded Monte
Carlo with known noise.
"""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.rotation import rotation_matrix
from service.photogrammetry.similarity3d import (
    PARAM_NAMES,
    Similarity3D,
    fit_similarity3d,
)

#: Object coordinates near Prague in EPSG:5514 (m).
OFFSET = np.array([-743000.0, -1043000.0, 300.0])


def block(
    rng: np.random.Generator, n: int = 10, angles: tuple[float, float, float] = (0.05, -0.08, 1.2)
) -> tuple[np.ndarray, np.ndarray, tuple[float, np.ndarray, np.ndarray]]:
    """A model (scale 1:2000, kappa 70 deg, tilted a few degrees) and its object points."""
    obj = OFFSET + rng.uniform([-400, -300, -15], [400, 300, 25], (n, 3))
    s_true = 2000.0
    R_true = rotation_matrix(*angles)
    t_true = OFFSET + np.array([12.0, -30.0, 1500.0])
    model = ((obj - t_true) @ R_true) / s_true  # apply_inverse, written out
    return model, obj, (s_true, R_true, t_true)


# -- known values -----------------------------------------------------------------------------


def test_known_value_scale_2_rotation_90_about_z() -> None:
    src = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    # by hand: (x, y, z) -> (1 - 2y, 2 + 2x, 3 + 2z)
    dst = np.array([[1.0, 4.0, 3.0], [-1.0, 2.0, 3.0], [1.0, 2.0, 5.0], [-1.0, 4.0, 5.0]])
    fit = fit_similarity3d(source=src, target=dst)
    assert fit.scale == pytest.approx(2.0, rel=1e-14)
    assert_allclose(fit.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-14)
    assert_allclose(fit.translation, [1.0, 2.0, 3.0], atol=1e-14)
    assert_allclose(fit.angles, [0.0, 0.0, np.pi / 2], atol=1e-14)
    assert fit.dof == 12 - 7
    assert fit.sigma0 is not None
    assert fit.sigma0 < 1e-14
    assert_allclose(fit.apply([[0.0, 0.0, 0.0]]), [[1.0, 2.0, 3.0]], atol=1e-14)
    assert_allclose(fit.apply_inverse(dst), src, atol=1e-14)
    assert PARAM_NAMES == ("tx", "ty", "tz", "omega", "phi", "kappa", "scale")
    assert_allclose(fit.params, [1, 2, 3, 0, 0, np.pi / 2, 2], atol=1e-14)
    assert_allclose(fit.transform.matrix, [[0, -2, 0, 1], [2, 0, 0, 2], [0, 0, 2, 3]], atol=1e-14)


def test_against_pycolmap_estimate_sim3d() -> None:
    rng = np.random.default_rng(42)
    model, obj, _ = block(rng, 12)
    noisy = obj + rng.normal(0, 0.05, obj.shape)
    fit = fit_similarity3d(source=model, target=noisy)
    sim = pycolmap.estimate_sim3d(model, noisy)
    assert sim is not None
    assert fit.scale == pytest.approx(float(sim.scale), rel=1e-10)
    assert_allclose(fit.rotation, sim.rotation.matrix(), rtol=0, atol=1e-10)
    assert_allclose(fit.translation, sim.translation, rtol=0, atol=1e-6)  # 1e6 m coordinates
    assert_allclose(fit.apply(model), (sim.matrix() @ np.c_[model, np.ones(12)].T).T, atol=1e-6)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_model_scales_and_large_object_coordinates(scale: float) -> None:
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (8, 3)) * 300.0 / scale
    R = rotation_matrix(0.3, -0.2, 2.5)
    t = OFFSET + np.array([5.0, 7.0, 900.0])
    dst = t + scale * src @ R.T
    fit = fit_similarity3d(source=src, target=dst)
    assert fit.scale == pytest.approx(scale, rel=1e-12)
    assert_allclose(fit.rotation, R, rtol=0, atol=1e-12)
    assert_allclose(fit.translation, t, rtol=0, atol=1e-7)
    assert np.abs(fit.residuals).max() < 1e-8


# -- properties -------------------------------------------------------------------------------

angles = st.tuples(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5), st.floats(-np.pi, np.pi))


@settings(max_examples=60, deadline=None)
@given(
    ang=angles,
    log_scale=st.floats(np.log(1e-3), np.log(1e4)),
    seed=st.integers(0, 2**32 - 1),
)
def test_round_trip_and_noise_free_recovery(
    ang: tuple[float, float, float], log_scale: float, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    scale = float(np.exp(log_scale))
    t = OFFSET + rng.uniform(-1e3, 1e3, 3)
    sim = Similarity3D.from_params([*t, *ang, scale])
    src = rng.uniform(-1, 1, (int(rng.integers(3, 15)), 3)) * 100.0 / scale
    dst = sim.apply(src)
    assert_allclose(sim.apply_inverse(dst), src, rtol=1e-9, atol=1e-9 / scale)
    assert_allclose(sim.inverse().apply(dst), src, rtol=1e-9, atol=1e-9 / scale)
    assert_allclose(sim.inverse().inverse().matrix, sim.matrix, rtol=1e-12, atol=1e-9)
    fit = fit_similarity3d(source=src, target=dst)
    assert fit.scale == pytest.approx(scale, rel=1e-9)
    assert_allclose(fit.rotation, sim.rotation, rtol=0, atol=1e-9)
    assert_allclose(fit.translation, t, rtol=0, atol=1e-6)
    assert_allclose(fit.params[[0, 1, 2, 6]], sim.params[[0, 1, 2, 6]], rtol=1e-9, atol=1e-6)
    wrapped = np.angle(np.exp(1j * (fit.params[3:6] - sim.params[3:6])))  # kappa = +-pi
    assert_allclose(wrapped, 0.0, atol=1e-8)


# -- per-coordinate weights -------------------------------------------------------------------


def mixed_weights(n: int, full: int, plan: int, sxy: float = 1.0, sz: float = 1.0) -> np.ndarray:
    """``full`` full points, then ``plan`` planimetric ones, the rest height-only."""
    W = np.zeros((n, 3))
    W[:full] = [1 / sxy**2, 1 / sxy**2, 1 / sz**2]
    W[full : full + plan, :2] = 1 / sxy**2
    W[full + plan :, 2] = 1 / sz**2
    return W


@pytest.mark.parametrize(
    ("n", "full", "plan"),
    [(10, 4, 3), (10, 2, 4), (3, 2, 0), (6, 0, 3), (8, 1, 2)],
)
def test_height_and_planimetric_control_recover_truth(n: int, full: int, plan: int) -> None:
    rng = np.random.default_rng(2)
    model, obj, (s, R, t) = block(rng, n)
    W = mixed_weights(n, full, plan)
    garbage = obj.copy()
    garbage[W == 0] = rng.uniform(-1e6, 1e6, int(np.count_nonzero(W == 0)))  # unknown values
    fit = fit_similarity3d(source=model, target=garbage, weights=W)
    assert fit.scale == pytest.approx(s, rel=1e-10)
    assert_allclose(fit.rotation, R, rtol=0, atol=1e-10)
    assert_allclose(fit.translation, t, rtol=0, atol=1e-6)
    assert fit.dof == int(np.count_nonzero(W)) - 7
    if fit.dof == 0:  # 2 full + 1 height point: the classic minimum
        assert fit.sigma0 is None
        assert_allclose(fit.covariance_small_rotation, fit.cofactor_small_rotation)


def test_zero_weight_component_has_no_influence() -> None:
    rng = np.random.default_rng(3)
    model, obj, _ = block(rng, 10)
    noisy = obj + rng.normal(0, 0.05, obj.shape)
    W = mixed_weights(10, 5, 2)  # 5 full, 2 planimetric, 3 height-only
    a = fit_similarity3d(source=model, target=noisy, weights=W)
    moved = noisy.copy()
    moved[5:7, 2] += 100.0  # heights of the planimetric points
    moved[7:, :2] -= 250.0  # plan of the height-only points
    b = fit_similarity3d(source=model, target=moved, weights=W)
    assert b.scale == pytest.approx(a.scale, rel=1e-12)
    assert_allclose(b.rotation, a.rotation, rtol=0, atol=1e-12)
    assert_allclose(b.translation, a.translation, rtol=0, atol=1e-8)
    assert_allclose(b.covariance, a.covariance, rtol=1e-8)
    c = fit_similarity3d(source=model, target=moved)  # with unit weights they do matter
    assert abs(c.translation - a.translation).max() > 1.0


def test_weighted_fit_matches_scipy() -> None:
    rng = np.random.default_rng(4)
    model, obj, (s, R, t) = block(rng, 9)
    sig = rng.uniform(0.01, 0.1, (9, 3))
    W = 1 / sig**2
    W[6:, :2] = 0.0
    W[4:6, 2] = 0.0
    noisy = obj + rng.normal(0, 1, obj.shape) * sig
    fit = fit_similarity3d(source=model, target=noisy, weights=W)
    # scipy in a centred object frame (its finite differences need O(1) magnitudes)
    c = obj.mean(axis=0)
    sw = np.sqrt(W)

    def fun(q: np.ndarray) -> np.ndarray:
        Rq = Rotation.from_rotvec(q[3:6]).as_matrix()
        return (sw * (noisy - c - q[:3] - q[6] * model @ Rq.T)).ravel()

    q0 = np.concatenate([t - c, Rotation.from_matrix(R).as_rotvec(), [s]])
    r = least_squares(fun, q0, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    R_ref = Rotation.from_rotvec(r.x[3:6]).as_matrix()
    assert r.x[6] == pytest.approx(fit.scale, rel=1e-9)
    assert_allclose(fit.rotation, R_ref, rtol=0, atol=1e-9)
    assert_allclose(fit.translation, c + r.x[:3], rtol=0, atol=1e-5)  # std ~ 0.03 m
    assert np.sum(W * fit.residuals**2) <= 2 * r.cost * (1 + 1e-10)


# -- statistics -------------------------------------------------------------------------------


def _monte_carlo(
    W: np.ndarray,
    sig: np.ndarray,
    unit_weights: bool = False,
    angles: tuple[float, float, float] = (0.05, -0.08, 1.2),
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Mean sigma0, spread of the estimates, mean predicted std and the mean NEES.

    NEES = (p - p_true)' C^-1 (p - p_true) with C the a-priori covariance (the cofactor matrix
    times sigma^2 for unit weights): its mean is the number of parameters, 7, when the whole
    covariance (correlations too) is right; over 200 trials its std is sqrt(14 / 200) = 0.26.
    """
    model, obj, (s, _, t) = block(np.random.default_rng(77), W.shape[0], angles)
    p_true = np.concatenate([t, angles, [s]])
    # 200 trials: the std of a std estimate is ~5 %, so 15 % is a 3-sigma bound per parameter
    # (3000 trials of the mixed case gave ratios 0.99 .. 1.016).
    noise = np.random.default_rng(1).normal(0, 1, (200,) + obj.shape) * sig
    fits = [
        fit_similarity3d(source=model, target=obj + e, weights=None if unit_weights else W)
        for e in noise
    ]
    est = np.array([f.params for f in fits])
    predicted = np.sqrt(np.mean([np.diag(f.covariance) for f in fits], axis=0))
    s0 = float(np.mean([f.sigma0 for f in fits]))
    C = fits[0].cofactor * (sig[0, 0] ** 2 if unit_weights else 1.0)
    d = est - p_true
    nees = float(np.mean(np.einsum("ti,ij,tj->t", d, np.linalg.inv(C), d)))
    return s0, est.std(axis=0, ddof=1), predicted, nees


def test_sigma0_and_covariance_are_honest() -> None:
    """10 full control points, 5 cm noise: unit weights give sigma0 ~ 0.05 m."""
    sig = np.full((10, 3), 0.05)
    s0, spread, predicted, nees = _monte_carlo(1 / sig**2, sig, unit_weights=True)
    assert s0 == pytest.approx(0.05, rel=0.10)
    assert_allclose(spread / predicted, 1.0, rtol=0.15)
    assert nees == pytest.approx(7.0, rel=0.12)


def test_covariance_honest_with_mixed_control() -> None:
    """4 full, 3 planimetric, 3 height points; sigma_xy 3 cm, sigma_z 8 cm, weights 1/sigma^2."""
    W = mixed_weights(10, 4, 3, sxy=0.03, sz=0.08)
    sig = np.where(W > 0, 1 / np.sqrt(np.where(W > 0, W, 1.0)), 0.0)
    s0, spread, predicted, nees = _monte_carlo(W, sig)
    assert s0 == pytest.approx(1.0, rel=0.10)
    assert_allclose(spread / predicted, 1.0, rtol=0.15)
    assert nees == pytest.approx(7.0, rel=0.12)


def test_covariance_honest_for_a_strongly_tilted_model() -> None:
    """omega 34 deg, phi -29 deg: omega-phi-kappa covariance far from the small rotation's."""
    sig = np.full((10, 3), 0.05)
    s0, spread, predicted, nees = _monte_carlo(1 / sig**2, sig, angles=(0.6, -0.5, 2.0))
    assert s0 == pytest.approx(1.0, rel=0.10)
    assert_allclose(spread / predicted, 1.0, rtol=0.15)
    assert nees == pytest.approx(7.0, rel=0.12)


def test_angle_covariance_transform_against_finite_differences() -> None:
    """covariance = G C_small G' with G = d(t, omega, phi, kappa, s) / d(t, d, s) numerically."""
    rng = np.random.default_rng(9)
    model, obj, _ = block(rng, 8, angles=(0.7, -0.9, 2.5))
    fit = fit_similarity3d(source=model, target=obj + rng.normal(0, 0.05, obj.shape))
    G = np.eye(7)
    e = 1e-7
    for j in range(3):
        d = np.zeros(3)
        d[j] = e
        plus = Similarity3D(
            scale=1.0, rotation=rotation_matrix(*d) @ fit.rotation, translation=np.zeros(3)
        )
        minus = Similarity3D(
            scale=1.0, rotation=rotation_matrix(*-d) @ fit.rotation, translation=np.zeros(3)
        )
        G[3:6, 3 + j] = (plus.angles - minus.angles) / (2 * e)
    assert_allclose(fit.covariance, G @ fit.covariance_small_rotation @ G.T, rtol=1e-6)


def test_gimbal_lock_fits_but_refuses_angles() -> None:
    rng = np.random.default_rng(6)
    src = rng.uniform(-1, 1, (6, 3))
    sim = Similarity3D(
        scale=3.0, rotation=rotation_matrix(0.4, np.pi / 2, 0.1), translation=[1, 2, 3]
    )
    fit = fit_similarity3d(source=src, target=sim.apply(src))
    assert_allclose(fit.rotation, sim.rotation, atol=1e-12)
    assert np.all(np.isfinite(fit.covariance_small_rotation))
    with pytest.raises(DegenerateConfiguration, match="gimbal lock"):
        _ = fit.covariance
    with pytest.raises(DegenerateConfiguration, match="gimbal lock"):
        _ = fit.angles


def test_result_arrays_are_read_only() -> None:
    model, obj, _ = block(np.random.default_rng(0))
    fit = fit_similarity3d(source=model, target=obj)
    for arr in (fit.rotation, fit.translation, fit.residuals, fit.covariance, fit.weights):
        with pytest.raises(ValueError, match="read-only"):
            arr.flat[0] = 1.0


# -- bad input --------------------------------------------------------------------------------


def test_bad_arrays() -> None:
    model, obj, _ = block(np.random.default_rng(0))
    bad = obj.copy()
    bad[4, 2] = np.nan
    with pytest.raises(NonFiniteInput, match=r"target: non-finite value at index \(4, 2\)"):
        fit_similarity3d(source=model, target=bad)
    with pytest.raises(NonFiniteInput, match="source"):
        fit_similarity3d(source=np.where(model > 0.1, np.inf, model), target=obj)
    with pytest.raises(ShapeMismatch, match=r"source: expected shape \(n, 3\)"):
        fit_similarity3d(source=model[:, :2], target=obj)
    with pytest.raises(ShapeMismatch, match="differ in length"):
        fit_similarity3d(source=model[:9], target=obj)
    with pytest.raises(ShapeMismatch, match="weights"):
        fit_similarity3d(source=model, target=obj, weights=np.ones((10, 2)))
    with pytest.raises(ShapeMismatch, match="negative weight at point 3"):
        fit_similarity3d(source=model, target=obj, weights=[1, 1, 1, -1, 1, 1, 1, 1, 1, 1])


def test_too_few_points_and_observations() -> None:
    model, obj, _ = block(np.random.default_rng(0))
    with pytest.raises(TooFewPoints, match="at least 3"):
        fit_similarity3d(source=model[:2], target=obj[:2])
    with pytest.raises(TooFewPoints, match="at least 3"):
        fit_similarity3d(source=model[:3], target=obj[:3], weights=[1, 1, 0])
    W = np.array([[1.0, 1, 1], [0, 0, 1], [0, 0, 1]])
    with pytest.raises(TooFewPoints, match="5 target coordinates"):
        fit_similarity3d(source=model[:3], target=obj[:3], weights=W)


def test_degenerate_layouts() -> None:
    line = np.outer(np.arange(5.0), [1.0, 2.0, 0.5])
    rng = np.random.default_rng(0)
    model, obj, _ = block(rng, 5)
    with pytest.raises(DegenerateConfiguration, match="source: the points are collinear"):
        fit_similarity3d(source=line, target=obj)
    with pytest.raises(DegenerateConfiguration, match="target: the points are collinear"):
        fit_similarity3d(source=model, target=OFFSET + line)
    with pytest.raises(DegenerateConfiguration, match=r"source: all points .* coincide"):
        fit_similarity3d(source=np.ones((5, 3)), target=obj)
    with pytest.raises(DegenerateConfiguration, match=r"target: all points .* coincide"):
        fit_similarity3d(source=model, target=np.tile(OFFSET, (5, 1)))
    W = np.ones((5, 3))
    W[:, 2] = 0.0
    with pytest.raises(DegenerateConfiguration, match="no target Z coordinate"):
        fit_similarity3d(source=model, target=obj, weights=W)
    # 2 full points and 3 height points, all in one vertical plane: the tilt about the line
    # through the full points is not determined.
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    src = np.column_stack([x, 0.5 * x, [0.0, 0.3, -0.2, 0.5, 0.1]])
    W = mixed_weights(5, 2, 0)
    with pytest.raises(DegenerateConfiguration):
        fit_similarity3d(source=src, target=src * 2.0 + OFFSET, weights=W)


def test_similarity3d_value_checks() -> None:
    with pytest.raises(ShapeMismatch, match="scale"):
        Similarity3D(scale=0.0, rotation=np.eye(3), translation=[0, 0, 0])
    with pytest.raises(ShapeMismatch, match="rotation: not a proper rotation"):
        Similarity3D(scale=1.0, rotation=np.diag([1.0, 1.0, -1.0]), translation=[0, 0, 0])
    with pytest.raises(ShapeMismatch, match="translation"):
        Similarity3D(scale=1.0, rotation=np.eye(3), translation=[0, 0])
    with pytest.raises(NonFiniteInput, match="translation"):
        Similarity3D(scale=1.0, rotation=np.eye(3), translation=[0, np.nan, 0])
    with pytest.raises(ShapeMismatch, match="params: expected 7 values"):
        Similarity3D.from_params([0, 0, 0, 0, 0, 0])
    with pytest.raises(ShapeMismatch, match=r"points: expected shape \(n, 3\)"):
        Similarity3D(scale=1.0, rotation=np.eye(3), translation=[0, 0, 0]).apply(np.ones((2, 2)))


def test_bad_iteration_limit() -> None:
    model, obj, _ = block(np.random.default_rng(0))
    with pytest.raises(ShapeMismatch, match="max_iterations"):
        fit_similarity3d(source=model, target=obj, max_iterations=0)
