"""Tests of service.photogrammetry.transforms2d.

References: OpenCV (estimateAffine2D, estimateAffinePartial2D, findHomography; it works in
float32, hence its tolerances), numpy lstsq for the linear kinds, scipy.optimize.least_squares
on the same weighted residual for every kind, closed-form known values, seeded Monte Carlo.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.optimize import least_squares

from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.transforms2d import (
    KINDS,
    MIN_POINTS,
    Transform2D,
    TransformKind,
    fit_transform2d,
)

# -- helpers ----------------------------------------------------------------------------------


def affine_params(
    sx: float, sy: float, rot: float, shear: float, tx: float, ty: float
) -> list[float]:
    """Affine parameters from the decomposition of the module docstring."""
    return [
        sx * np.cos(rot),
        -sy * np.sin(rot + shear),
        tx,
        sx * np.sin(rot),
        sy * np.cos(rot + shear),
        ty,
    ]


def random_params(
    kind: TransformKind, rng: np.random.Generator, extent: float = 100.0
) -> np.ndarray:
    """Well-conditioned parameters for points in [-extent, extent]^2."""
    rot = rng.uniform(-np.pi, np.pi)
    t = rng.uniform(-1e3, 1e3, 2)
    if kind == "congruent":
        return np.array([t[0], t[1], rot])
    if kind == "similarity":
        m = np.exp(rng.uniform(np.log(1e-2), np.log(1e2)))
        return np.array([m * np.cos(rot), m * np.sin(rot), t[0], t[1]])
    sx, sy = np.exp(rng.uniform(np.log(0.2), np.log(5.0), 2))
    p = affine_params(sx, sy, rot, rng.uniform(-0.5, 0.5), t[0], t[1])
    if kind == "affine":
        return np.array(p)
    # denominator 1 + h31 x + h32 y within [0.6, 1.4] on the box
    h3 = rng.uniform(-0.2, 0.2, 2) / extent
    return np.array([*p, *h3])


def model(kind: TransformKind, p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Independent evaluation of each kind's formula (module docstring), written out."""
    X, Y = x[:, 0], x[:, 1]
    if kind == "congruent":
        c, s = np.cos(p[2]), np.sin(p[2])
        return np.stack([c * X - s * Y + p[0], s * X + c * Y + p[1]], axis=1)
    if kind == "similarity":
        a, b, tx, ty = p
        return np.stack([a * X - b * Y + tx, b * X + a * Y + ty], axis=1)
    if kind == "affine":
        return np.stack([p[0] * X + p[1] * Y + p[2], p[3] * X + p[4] * Y + p[5]], axis=1)
    d = p[6] * X + p[7] * Y + 1.0
    return np.stack([(p[0] * X + p[1] * Y + p[2]) / d, (p[3] * X + p[4] * Y + p[5]) / d], axis=1)


def scipy_reference(
    kind: TransformKind, src: np.ndarray, dst: np.ndarray, W: np.ndarray, p0: np.ndarray
) -> np.ndarray:
    """Weighted least squares of the target residual with scipy (LM, tight tolerances)."""
    sw = np.sqrt(W)

    def fun(p: np.ndarray) -> np.ndarray:
        return (sw * (dst - model(kind, p, src))).ravel()

    def jac_projective(p: np.ndarray) -> np.ndarray:
        X, Y = src[:, 0], src[:, 1]
        one, zero = np.ones_like(X), np.zeros_like(X)
        d = p[6] * X + p[7] * Y + 1.0
        u, v = model(kind, p, src).T
        du = np.stack([X, Y, one, zero, zero, zero, -u * X, -u * Y], axis=1) / d[:, None]
        dv = np.stack([zero, zero, zero, X, Y, one, -v * X, -v * Y], axis=1) / d[:, None]
        return -(sw[:, :, None] * np.stack([du, dv], axis=1)).reshape(-1, 8)

    # finite-difference Jacobians stall LM ~1e-5 sigma short of the minimum on the projective
    jac = jac_projective if kind == "projective" else "3-point"
    r = least_squares(
        fun, p0, jac=jac, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15
    )
    return np.asarray(r.x)


def fiducial_layout() -> np.ndarray:
    """Eight fiducials of a 23 cm film frame scanned at 12 um: pixel positions (col, row)."""
    mm = np.array(
        [
            [110, 0],
            [-110, 0],
            [0, 110],
            [0, -110],
            [106, 106],
            [-106, -106],
            [-106, 106],
            [106, -106],
        ],
        dtype=float,
    )
    return np.column_stack([9600 + mm[:, 0] / 0.012, 9600 - mm[:, 1] / 0.012])


# -- known values -----------------------------------------------------------------------------


def test_known_values_and_matrix() -> None:
    t = Transform2D(kind="congruent", params=[10.0, 20.0, np.pi / 2])
    assert_allclose(t.apply([[1.0, 0.0], [0.0, 1.0]]), [[10.0, 21.0], [9.0, 20.0]], atol=1e-12)
    assert t.scale == 1.0
    assert t.rotation == pytest.approx(np.pi / 2)
    s = Transform2D(kind="similarity", params=[0.0, 2.0, 1.0, 1.0])  # scale 2, 90 deg
    assert_allclose(s.apply([3.0, 4.0]), [[1 - 8.0, 1 + 6.0]], atol=1e-12)
    assert s.scale == pytest.approx(2.0)
    assert s.rotation == pytest.approx(np.pi / 2)
    assert s.shear == pytest.approx(0.0, abs=1e-15)
    h = Transform2D(kind="projective", params=[1, 0, 0, 0, 1, 0, 0.5, 0])
    assert_allclose(h.apply([2.0, 4.0]), [[1.0, 2.0]])
    assert_allclose(h.matrix, [[1, 0, 0], [0, 1, 0], [0.5, 0, 1]])


@pytest.mark.parametrize(
    ("sx", "sy", "rot", "shear"),
    [(0.012, 0.0119, 0.003, 0.0004), (2.0, 0.5, -2.5, -0.3), (0.012, -0.0121, 0.01, -0.0007)],
)
def test_affine_decomposition_recovers_its_parts(
    sx: float, sy: float, rot: float, shear: float
) -> None:
    t = Transform2D(kind="affine", params=affine_params(sx, sy, rot, shear, 1.0, 2.0))
    assert t.scale_x == pytest.approx(sx, rel=1e-12)
    assert t.scale_y == pytest.approx(sy, rel=1e-12)
    assert t.rotation == pytest.approx(rot, abs=1e-12)
    assert t.shear == pytest.approx(shear, abs=1e-12)


def test_fiducial_io_pixel_to_mm_is_a_reflection_with_small_shear() -> None:
    px = fiducial_layout()
    mm_true = affine_params(0.012, -0.01201, 0.002, 0.0003, -115.2, 115.2)
    mm = model("affine", np.array(mm_true), px)
    fit = fit_transform2d("affine", source=px, target=mm)
    assert_allclose(fit.params, mm_true, rtol=1e-12, atol=1e-11)
    assert fit.scale_y < 0  # rows down -> y up
    assert fit.shear == pytest.approx(0.0003, abs=1e-12)
    assert fit.rotation == pytest.approx(0.002, abs=1e-12)
    assert fit.iterations == 0
    assert fit.residuals.shape == (8, 2)
    assert np.abs(fit.residuals).max() < 1e-12


# -- against OpenCV and plain least squares --------------------------------------------------


@pytest.fixture
def scene() -> tuple[np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(20240601)
    return rng.uniform(0, 4000, (30, 2)), rng


def test_affine_against_opencv_and_lstsq(scene: tuple[np.ndarray, np.random.Generator]) -> None:
    src, rng = scene
    p_true = np.array(affine_params(0.9, 1.1, 0.1, 0.05, 100.0, -50.0))
    dst = model("affine", p_true, src)
    fit = fit_transform2d("affine", source=src, target=dst)
    assert_allclose(fit.params, p_true, rtol=1e-12, atol=1e-10)
    M, inliers = cv2.estimateAffine2D(src, dst, method=cv2.LMEDS)
    assert inliers.all()
    # OpenCV works in float32: its transformed points agree to ~1e-8 of the 4000 px extent.
    assert np.abs(src @ M[:, :2].T + M[:, 2] - fit.apply(src)).max() < 1e-3

    noisy = dst + rng.normal(0, 0.5, dst.shape)
    fit = fit_transform2d("affine", source=src, target=noisy)
    design = np.column_stack([src, np.ones(30)])
    ref = np.linalg.lstsq(design, noisy, rcond=None)[0]  # (3, 2): columns x', y'
    assert_allclose(fit.params, ref.T.ravel(), rtol=1e-11, atol=1e-9)
    M, inliers = cv2.estimateAffine2D(src, noisy, method=cv2.LMEDS)
    assert inliers.all()
    assert np.abs((M.ravel() - fit.params) / fit.param_std).max() < 0.01


def test_similarity_against_opencv_and_lstsq(scene: tuple[np.ndarray, np.random.Generator]) -> None:
    src, rng = scene
    p_true = np.array([0.97 * np.cos(0.3), 0.97 * np.sin(0.3), 250.0, -80.0])
    dst = model("similarity", p_true, src)
    fit = fit_transform2d("similarity", source=src, target=dst)
    assert_allclose(fit.params, p_true, rtol=1e-12, atol=1e-10)
    M, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.LMEDS)
    assert np.abs(src @ M[:, :2].T + M[:, 2] - fit.apply(src)).max() < 1e-3

    noisy = dst + rng.normal(0, 0.5, dst.shape)
    fit = fit_transform2d("similarity", source=src, target=noisy)
    one, zero = np.ones(30), np.zeros(30)
    design = np.concatenate(
        [
            np.column_stack([src[:, 0], -src[:, 1], one, zero]),
            np.column_stack([src[:, 1], src[:, 0], zero, one]),
        ]
    )
    ref = np.linalg.lstsq(design, np.concatenate([noisy[:, 0], noisy[:, 1]]), rcond=None)[0]
    assert_allclose(fit.params, ref, rtol=1e-11, atol=1e-9)
    M, inliers = cv2.estimateAffinePartial2D(src, noisy, method=cv2.LMEDS)
    assert inliers.all()
    cv_params = np.array([M[0, 0], M[1, 0], M[0, 2], M[1, 2]])
    assert np.abs((cv_params - fit.params) / fit.param_std).max() < 0.01
    assert fit.scale == pytest.approx(np.hypot(*ref[:2]), rel=1e-11)


def test_projective_against_opencv_and_scipy(scene: tuple[np.ndarray, np.random.Generator]) -> None:
    src, rng = scene
    p_true = np.array([0.9, 0.1, 100.0, -0.05, 1.1, -50.0, 1e-5, -2e-5])
    dst = model("projective", p_true, src)
    fit = fit_transform2d("projective", source=src, target=dst)
    assert_allclose(fit.apply(src), dst, rtol=0, atol=1e-9)
    assert_allclose(fit.params, p_true, rtol=1e-9, atol=1e-12)
    H, _ = cv2.findHomography(src, dst, 0)
    assert np.abs(cv2.perspectiveTransform(src[None], H)[0] - fit.apply(src)).max() < 1e-3

    noisy = dst + rng.normal(0, 0.5, dst.shape)
    fit = fit_transform2d("projective", source=src, target=noisy)
    H, _ = cv2.findHomography(src, noisy, 0)
    h_cv = (H / H[2, 2]).ravel()[:8]
    # OpenCV minimises the same error but stops its LM early: loose.
    assert np.abs((h_cv - fit.params) / fit.param_std).max() < 0.1
    # scipy on the same residual, started from OpenCV's solution: tight.
    ref = scipy_reference("projective", src, noisy, np.ones((30, 2)), h_cv)
    assert np.abs((ref - fit.params) / fit.param_std).max() < 1e-4
    cost_ours = np.sum(fit.residuals**2)
    cost_ref = np.sum((noisy - model("projective", ref, src)) ** 2)
    assert cost_ours <= cost_ref * (1 + 1e-12)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("per_coordinate", [False, True])
def test_weighted_fit_matches_scipy(kind: TransformKind, per_coordinate: bool) -> None:
    rng = np.random.default_rng(7)
    src = rng.uniform(-100, 100, (15, 2))
    p_true = random_params(kind, rng)
    sig = rng.uniform(0.01, 0.2, (15, 2) if per_coordinate else (15, 1)) * np.ones((15, 2))
    dst = model(kind, p_true, src) + rng.normal(0, 1, (15, 2)) * sig
    W = 1 / sig**2
    fit = fit_transform2d(kind, source=src, target=dst, weights=W if per_coordinate else W[:, 0])
    ref = scipy_reference(kind, src, dst, W, p_true)
    # in units of the parameters' standard deviations (measured: 1e-10, projective 1e-6)
    assert np.abs((ref - fit.params) / fit.param_std).max() < (
        1e-5 if kind == "projective" else 1e-8
    )
    cost_ours = np.sum(W * fit.residuals**2)
    assert cost_ours <= np.sum(W * (dst - model(kind, ref, src)) ** 2) * (1 + 1e-12)
    if kind == "congruent":
        assert (fit.iterations == 0) is (not per_coordinate)  # closed form for isotropic
    assert fit.dof == 30 - len(fit.params)
    assert fit.sigma0 == pytest.approx(np.sqrt(np.sum(W * fit.residuals**2) / fit.dof))


def test_large_offsets_stay_exact() -> None:
    """Pixels of a 20k scan to S-JTSK coordinates (-7e5, -1e6): normalisation keeps it exact."""
    rng = np.random.default_rng(11)
    src = rng.uniform(0, 20000, (12, 2))
    for kind, p_true in [
        ("similarity", np.array([0.1 * np.cos(2.0), 0.1 * np.sin(2.0), -743000.0, -1043000.0])),
        ("affine", np.array(affine_params(0.1, 0.1001, 2.0, 1e-3, -743000.0, -1043000.0))),
        ("projective", np.array([*affine_params(0.1, 0.1, 2.0, 0, -743000.0, -1043000.0), 0, 0])),
    ]:
        dst = model(kind, p_true, src)
        fit = fit_transform2d(kind, source=src, target=dst)
        assert np.abs(fit.residuals).max() < 1e-8, kind  # 1e6 m coordinates: ~1e-10 rounding
        assert_allclose(fit.inverse().apply(dst), src, rtol=0, atol=1e-6)


# -- properties -------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1))
def test_inverse_round_trip(kind: TransformKind, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = Transform2D(kind=kind, params=random_params(kind, rng))
    x = rng.uniform(-100, 100, (20, 2))
    inv = t.inverse()
    assert inv.kind == kind
    assert_allclose(inv.apply(t.apply(x)), x, rtol=0, atol=1e-8)
    assert_allclose(inv.inverse().params, t.params, rtol=1e-10, atol=1e-10)
    assert_allclose(inv.matrix @ t.matrix / (inv.matrix @ t.matrix)[2, 2], np.eye(3), atol=1e-9)
    # Jacobian against central differences
    J = t.jacobian(x[:3])
    e = 1e-5
    for j in range(2):
        dx = np.zeros(2)
        dx[j] = e
        num = (t.apply(x[:3] + dx) - t.apply(x[:3] - dx)) / (2 * e)
        assert_allclose(J[:, :, j], num, rtol=1e-6, atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(KINDS), seed=st.integers(0, 2**32 - 1), n=st.integers(0, 12))
def test_noise_free_fit_recovers_params(kind: TransformKind, seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    p_true = random_params(kind, rng)
    src = rng.uniform(-100, 100, (MIN_POINTS[kind] + n, 2))
    dst = model(kind, p_true, src)
    fit = fit_transform2d(kind, source=src, target=dst)
    if kind == "congruent":
        assert_allclose(np.cos(fit.params[2] - p_true[2]), 1.0, atol=1e-14)
        assert_allclose(fit.params[:2], p_true[:2], rtol=1e-9, atol=1e-9)
    else:
        assert_allclose(fit.params, p_true, rtol=1e-9, atol=1e-12 * np.abs(p_true).max())
    assert_allclose(fit.apply(src), dst, rtol=0, atol=1e-8)
    assert Transform2D(kind=fit.kind, params=list(fit.params)).apply(src).tolist() == (
        fit.apply(src).tolist()
    )


# -- statistics -------------------------------------------------------------------------------


def _monte_carlo(
    kind: TransformKind, src: np.ndarray, p_true: np.ndarray, sig: np.ndarray, trials: int = 200
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Mean sigma0, spread of the estimates, mean predicted std and mean NEES over ``trials``.

    NEES = (p - p_true)' Q^-1 (p - p_true) with Q the cofactor matrix (the a-priori covariance,
    weights being 1/sigma^2): its mean is the number of parameters u when the whole covariance
    matrix (correlations too) is right; its std over 200 trials is sqrt(2 u / 200).
    """
    rng = np.random.default_rng(99)
    dst = model(kind, p_true, src)
    noise = rng.normal(0, 1, (trials,) + dst.shape) * sig
    W = 1 / sig**2
    fits = [fit_transform2d(kind, source=src, target=dst + e, weights=W) for e in noise]
    est = np.array([f.params for f in fits])
    predicted = np.sqrt(np.mean([np.diag(f.covariance) for f in fits], axis=0))
    s0 = float(np.mean([f.sigma0 for f in fits]))
    d = est - p_true
    nees = float(np.mean(np.einsum("ti,ij,tj->t", d, np.linalg.inv(fits[0].cofactor), d)))
    return s0, est.std(axis=0, ddof=1), predicted, nees


@pytest.mark.parametrize(
    ("kind", "p_true"),
    [
        ("affine", np.array(affine_params(0.012, -0.012, 0.002, 0.0003, -115.2, 115.2))),
        ("similarity", np.array([0.012, 0.0001, -115.0, 115.0])),
        ("projective", np.array([*affine_params(0.012, -0.012, 0.002, 0, -115, 115), 1e-7, 2e-7])),
    ],
)
def test_sigma0_and_covariance_are_honest(kind: TransformKind, p_true: np.ndarray) -> None:
    """Fiducial IO, 8 marks, 4 um noise: sigma0 and the predicted std match 200 trials."""
    src = fiducial_layout()
    sigma = 0.004
    s0, spread, predicted, nees = _monte_carlo(kind, src, p_true, np.full((8, 2), sigma))
    # weights 1/sigma^2 make sigma0 unitless, ~ 1 (unit weights: below, sigma0 in mm)
    assert s0 == pytest.approx(1.0, rel=0.10)
    assert_allclose(spread / predicted, 1.0, rtol=0.15)
    assert nees == pytest.approx(len(p_true), rel=0.15)


def test_covariance_honest_with_unequal_per_coordinate_sigmas() -> None:
    rng = np.random.default_rng(5)
    src = rng.uniform(-100, 100, (12, 2))
    sig = rng.uniform(0.01, 0.1, (12, 2))
    p_true = np.array(affine_params(1.1, 0.9, 0.4, 0.1, 5.0, -3.0))
    s0, spread, predicted, nees = _monte_carlo("affine", src, p_true, sig)
    assert s0 == pytest.approx(1.0, rel=0.10)
    assert_allclose(spread / predicted, 1.0, rtol=0.15)
    assert nees == pytest.approx(6.0, rel=0.15)


def test_unit_weights_give_sigma0_in_target_units() -> None:
    rng = np.random.default_rng(8)
    src = fiducial_layout()
    p_true = np.array(affine_params(0.012, -0.012, 0.0, 0.0, -115.2, 115.2))
    dst = model("affine", p_true, src)
    s0 = [
        fit_transform2d("affine", source=src, target=dst + rng.normal(0, 0.003, dst.shape)).sigma0
        for _ in range(200)
    ]
    assert np.mean(s0) == pytest.approx(0.003, rel=0.10)


def test_minimal_configuration_has_no_sigma0() -> None:
    src = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    dst = src * 2 + 1
    fit = fit_transform2d("affine", source=src, target=dst, weights=[4.0, 4.0, 4.0])
    assert fit.dof == 0
    assert fit.sigma0 is None
    assert_allclose(fit.covariance, fit.cofactor)
    # a-priori sigma 0.5 on each target coordinate; the fit is exact, so tx = x'_0 (point 0 is
    # the origin) and a11 = (x'_1 - x'_0) / 10
    assert fit.param_std[2] == pytest.approx(0.5, rel=1e-12)
    assert fit.param_std[0] == pytest.approx(0.5 * np.sqrt(2) / 10, rel=1e-12)


def test_zero_weight_coordinate_has_no_influence() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(-100, 100, (10, 2))
    for kind in KINDS:
        dst = model(kind, random_params(kind, rng), src) + rng.normal(0, 0.1, (10, 2))
        W = np.ones((10, 2))
        W[2, 0] = 0.0  # x' of point 2 unobserved
        W[5, 1] = 0.0  # y' of point 5 unobserved
        a = fit_transform2d(kind, source=src, target=dst, weights=W)
        moved = dst.copy()
        moved[2, 0] += 1e3
        moved[5, 1] -= 5e2
        b = fit_transform2d(kind, source=src, target=moved, weights=W)
        assert_allclose(b.params, a.params, rtol=1e-9, atol=1e-9)
        assert a.dof == 18 - len(a.params)
        # and the weight matters: with it, the same perturbation moves the fit
        c = fit_transform2d(kind, source=src, target=moved)
        assert np.abs(c.params - a.params).max() > 1e-3


def test_result_arrays_are_read_only() -> None:
    src = fiducial_layout()
    fit = fit_transform2d("affine", source=src, target=src * 0.01)
    for arr in (fit.params, fit.residuals, fit.covariance, fit.cofactor, fit.weights, fit.matrix):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0


# -- bad input --------------------------------------------------------------------------------


def test_unknown_kind() -> None:
    with pytest.raises(ShapeMismatch, match="kind: unknown transform kind 'helmert'"):
        fit_transform2d("helmert", source=np.eye(2), target=np.eye(2))  # type: ignore[arg-type]
    with pytest.raises(ShapeMismatch, match="kind"):
        Transform2D(kind="rigid", params=[0, 0, 0])  # type: ignore[arg-type]


def test_bad_arrays() -> None:
    src = fiducial_layout()
    dst = src * 0.01
    bad = dst.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteInput, match=r"target: non-finite value at index \(3, 1\)"):
        fit_transform2d("affine", source=src, target=bad)
    with pytest.raises(NonFiniteInput, match="source"):
        fit_transform2d("affine", source=np.where(src > 1e4, np.inf, src), target=dst)
    with pytest.raises(ShapeMismatch, match=r"source: expected shape \(n, 2\)"):
        fit_transform2d("affine", source=np.ones((8, 3)), target=dst)
    with pytest.raises(ShapeMismatch, match="differ in length"):
        fit_transform2d("affine", source=src[:7], target=dst)
    with pytest.raises(ShapeMismatch, match="weights"):
        fit_transform2d("affine", source=src, target=dst, weights=np.ones(7))
    with pytest.raises(ShapeMismatch, match="negative weight at point 4"):
        fit_transform2d("affine", source=src, target=dst, weights=[1, 1, 1, 1, -1, 1, 1, 1])
    with pytest.raises(NonFiniteInput, match="weights"):
        fit_transform2d("affine", source=src, target=dst, weights=[1, 1, 1, 1, np.nan, 1, 1, 1])
    with pytest.raises(ShapeMismatch, match="source: not a numeric array"):
        fit_transform2d("affine", source=[["a", "b"]] * 8, target=dst)


@pytest.mark.parametrize("kind", KINDS)
def test_too_few_points(kind: TransformKind) -> None:
    m = MIN_POINTS[kind]
    src = np.array([[0.0, 0.0], [10.0, 1.0], [2.0, 12.0], [11.0, 9.0]])[: m - 1]
    with pytest.raises(TooFewPoints, match=f"needs at least {m}"):
        fit_transform2d(kind, source=src, target=src)
    # enough points, but zero weights take one away
    src = np.array([[0.0, 0.0], [10.0, 1.0], [2.0, 12.0], [11.0, 9.0]])[:m]
    w = np.ones(m)
    w[0] = 0.0
    with pytest.raises(TooFewPoints, match="positive weight"):
        fit_transform2d(kind, source=src, target=src, weights=w)


def test_too_few_weighted_coordinates() -> None:
    src = np.array([[0.0, 0.0], [10.0, 1.0], [2.0, 12.0]])
    W = np.ones((3, 2))
    W[0, 0] = 0.0
    with pytest.raises(TooFewPoints, match="5 target coordinates"):
        fit_transform2d("affine", source=src, target=src, weights=W)
    W = np.ones((4, 2))
    W[:, 1] = 0.0
    with pytest.raises(DegenerateConfiguration, match="no target y coordinate"):
        fit_transform2d("congruent", source=np.eye(4, 2), target=np.eye(4, 2), weights=W)


@pytest.mark.parametrize("kind", KINDS)
def test_coincident_points(kind: TransformKind) -> None:
    src = np.array([[5.0, 5.0]] * 5)
    dst = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 0.5]])
    with pytest.raises(DegenerateConfiguration, match=r"source: all points .* coincide"):
        fit_transform2d(kind, source=src, target=dst)
    with pytest.raises(DegenerateConfiguration, match=r"target: all points .* coincide"):
        fit_transform2d(kind, source=dst, target=src)
    m = MIN_POINTS[kind]
    if m > 2:  # with two points, a pair that coincides is "all points coincide" (above)
        pair = dst[:m].copy()
        pair[m - 1] = pair[0]
        with pytest.raises(DegenerateConfiguration, match=f"points 0 and {m - 1} coincide"):
            fit_transform2d(kind, source=pair, target=dst[:m])


@pytest.mark.parametrize("kind", ["affine", "projective"])
def test_collinear_points(kind: TransformKind) -> None:
    line = np.column_stack([np.arange(6.0), 2 * np.arange(6.0) + 1])
    good = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, 0.5], [0.3, 2.0]])
    with pytest.raises(DegenerateConfiguration, match="source: the points are collinear"):
        fit_transform2d(kind, source=line, target=good)
    with pytest.raises(DegenerateConfiguration, match="target: the points are collinear"):
        fit_transform2d(kind, source=good, target=line)


def test_collinear_points_are_fine_for_similarity() -> None:
    line = np.column_stack([np.arange(6.0), 2 * np.arange(6.0) + 1])
    fit = fit_transform2d("similarity", source=line, target=line * 3)
    assert fit.scale == pytest.approx(3.0)


def test_three_of_four_collinear_projective() -> None:
    src = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    dst = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    with pytest.raises(DegenerateConfiguration, match="source: points 0, 1, 3 are collinear"):
        fit_transform2d("projective", source=src, target=dst)
    with pytest.raises(DegenerateConfiguration, match="target: points 0, 1, 3 are collinear"):
        fit_transform2d("projective", source=dst, target=src)


def test_degenerate_weights_are_named() -> None:
    # Five points, but the weighted ones are collinear: caught by the design-matrix check.
    src = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0], [0.0, 5.0]])
    W = np.ones((5, 2))
    W[4, :] = 0.0
    with pytest.raises(DegenerateConfiguration, match="collinear"):
        fit_transform2d("affine", source=src, target=src, weights=W)
    W[4, :] = [1.0, 0.0]  # only x' of the fifth point: y' equations stay degenerate
    with pytest.raises(DegenerateConfiguration, match="do not determine"):
        fit_transform2d("affine", source=src, target=src, weights=W)


def test_transform2d_bad_params() -> None:
    with pytest.raises(ShapeMismatch, match="params: the affine transform has 6 parameters"):
        Transform2D(kind="affine", params=[1, 0, 0, 0, 1])
    with pytest.raises(NonFiniteInput, match="params"):
        Transform2D(kind="similarity", params=[1, np.nan, 0, 0])
    with pytest.raises(DegenerateConfiguration, match="singular"):
        Transform2D(kind="affine", params=[1, 2, 0, 2, 4, 0])
    with pytest.raises(DegenerateConfiguration, match="singular"):
        Transform2D(kind="similarity", params=[0, 0, 1, 1])
    h = Transform2D(kind="projective", params=[1, 0, 0, 0, 1, 0, 0.5, 0])
    with pytest.raises(DegenerateConfiguration, match="point 1 lies on the vanishing line"):
        h.apply([[0.0, 0.0], [-2.0, 3.0]])
    with pytest.raises(ShapeMismatch, match="not defined for a projective"):
        _ = h.rotation
    a = Transform2D(kind="affine", params=[1, 0, 0, 0, 1, 0])
    with pytest.raises(ShapeMismatch, match="no single scale"):
        _ = a.scale
    with pytest.raises(ShapeMismatch, match=r"points: expected shape \(n, 2\)"):
        a.apply(np.ones((3, 3)))


def test_bad_iteration_limit() -> None:
    src = fiducial_layout()
    with pytest.raises(ShapeMismatch, match="max_iterations"):
        fit_transform2d("projective", source=src, target=src, max_iterations=0)
