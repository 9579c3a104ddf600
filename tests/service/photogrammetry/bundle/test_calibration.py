"""Self-calibration with weighted priors, held parameters, correlations and the diagnosis of
a failed adjustment, on seeded synthetic blocks with known truth (service.photogrammetry.
simulate) and a finite-difference reference written here from the model's docstring."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from service.photogrammetry.bundle.problem import BundleProblem, problem_from_arrays
from service.photogrammetry.bundle.solver import (
    AdjustmentOptions,
    adjust,
)
from service.photogrammetry.collinearity import project
from service.photogrammetry.errors import (
    NonFiniteInput,
    ShapeMismatch,
)
from service.photogrammetry.rotation import rotation_matrix
from service.synthetic.simulate import simulate_block
from tests.service.photogrammetry.bundle.blocks import ALL, PIXEL, consumer_block, distorted


def _radial_px(cal: np.ndarray, r0: float, r: np.ndarray) -> np.ndarray:
    rho = r / r0
    return r * (cal[3] * rho**2 + cal[4] * rho**4 + cal[5] * rho**6) / PIXEL


@pytest.mark.parametrize("seed", [1, 2])
def test_strong_distortion_from_zero_with_priors_converges(seed: int) -> None:
    """60 px of barrel distortion at the corner, the start without distortion, f 1 % off and
    the principal point 70 um off; priors: f 3 % (0.9 mm), principal point 0.3 mm,
    distortion free. The flat block cannot determine f (its correlation with the mean flying
    height is 0.9999): it is held at its prior and named; the adjustment then converges in
    at most 25 iterations (19 and 16 here, 1-2 s; 30 and 17 with f left free, whose crawl
    along the flying height ends 1.4 % and 0.4 % off the truth; 58 and 29 before the damping
    of the calibration was predicted with the scale it is solved with), the radial distortion
    within 0.25 px of the truth (0.13 and 0.08 px) up to 0.85 of the largest measured
    radius, the principal point within 3 sigma."""
    b, k1 = consumer_block(seed)
    p = distorted(
        b,
        k1,
        focal_mm=[30.0],
        principal_point_mm=[[0.05, -0.05]],
        calibration_prior_sigma=[[0.9, 0.3, 0.3, np.inf, np.inf, np.inf, np.inf, np.inf]],
        calibration_start=[[30.3, 0.05, -0.05, 0, 0, 0, 0, 0]],  # f 1 % off the prior 30.0
    )
    t0 = time.perf_counter()
    r = adjust(p, AdjustmentOptions(blunder_detection=False, self_calibration=ALL))
    elapsed = time.perf_counter() - t0
    assert r.converged
    assert r.iterations <= 25, r.iterations
    assert 0.9 < r.sigma0 < 1.1
    assert r.calibration is not None
    assert r.calibration_sigma is not None
    assert r.calibration_held is not None
    assert r.calibration_estimated is not None
    assert r.calibration_held[0].tolist() == [True] + [False] * 7
    assert not r.calibration_estimated[0, 0]
    assert r.calibration_estimated[0, 1:].all()
    assert r.calibration[0, 0] == 30.0  # held at its prior
    assert any("f is not determined" in w and "flying height" in w for w in r.warnings)
    assert r.calibration_radius_mm is not None
    r0 = float(r.calibration_radius_mm[0])
    radii = np.linspace(0.0, 0.85 * r0, 8)
    err = _radial_px(r.calibration[0], r0, radii) - k1 * radii**3 / PIXEL
    assert np.abs(err).max() < 0.25, err
    assert np.all(np.abs(r.calibration[0, 1:3]) < 3 * r.calibration_sigma[0, 1:3])
    assert r.calibration_sigma[0, 0] == 0.9  # held: known to its prior's sigma
    # The priors on x0, y0 count as observations.
    plain = adjust(
        dataclasses.replace(p, calibration_prior_sigma=np.full((1, 8), np.inf)),
        AdjustmentOptions(blunder_detection=False, self_calibration=ALL, hold_undetermined=False),
    )
    assert plain.iterations > r.iterations
    assert plain.calibration is not None
    assert abs(plain.calibration[0, 0] / 30.0 - 1) > 0.003  # f drifted with the height
    print(
        f"seed {seed}: {r.iterations} its {elapsed:.2f} s, max err {np.abs(err).max():.3f} px,"
        f" free: {plain.iterations} its, f {plain.calibration[0, 0]:.3f}"
    )


def test_a_held_focal_length_carries_its_prior_into_the_exterior_sigmas() -> None:
    """f held at a prior 1 % (one prior sigma, 0.3 mm) off the truth on the flat consumer
    block: every projection centre's height is off by about the flying height times the
    relative error of f (300 m x 1 % = 3 m: the image scale f / H is what the block
    determines), and the reported sigma of Z must say so (consider covariance,
    ``statistics.consider_covariance``). Closed form: sigma_Z^2 = sigma_Z,est^2 +
    (H s_f / f)^2 with H the height above the mean ground, within 15 %; error / sigma of Z
    within 0.7-1.4 (the error is one prior sigma by construction). Without the held
    parameter's uncertainty the reported sigma is the estimation's alone, some 10-30 cm:
    error / sigma over 10."""
    b, k1 = consumer_block(5)
    s_f = 0.3
    p = distorted(
        b,
        k1,
        focal_mm=[30.0 + s_f],  # the prior and the start
        calibration_prior_sigma=[[s_f, 0.3, 0.3] + [np.inf] * 5],
    )
    r = adjust(p, AdjustmentOptions(blunder_detection=False, self_calibration=ALL))
    assert r.calibration_held is not None
    assert r.calibration_held[0, 0], r.warnings
    assert r.calibration_sigma is not None
    assert r.calibration_sigma[0, 0] == s_f
    assert r.covariance_calibration is not None
    assert np.sqrt(r.covariance_calibration[0, 0, 0]) == pytest.approx(s_f, rel=1e-6)
    assert r.covariance_exterior is not None
    sd = np.sqrt(np.diagonal(r.covariance_exterior, axis1=1, axis2=2))
    height = b.true_position[:, 2] - b.true_points[:, 2].mean()
    err_z = r.position[:, 2] - b.true_position[:, 2]
    # The estimation alone: the same block with f exactly known (held by the caller).
    exact = adjust(
        dataclasses.replace(p, calibration_prior_sigma=np.array([[0.0, 0.3, 0.3] + [np.inf] * 5])),
        AdjustmentOptions(blunder_detection=False, self_calibration=ALL),
    )
    assert exact.covariance_exterior is not None
    sd_est = np.sqrt(np.diagonal(exact.covariance_exterior, axis1=1, axis2=2))
    expected = np.sqrt(sd_est[:, 2] ** 2 + (height * s_f / (30.0 + s_f)) ** 2)
    print(
        f"Z error {np.sqrt(np.mean(err_z**2)):.2f} m, sigma {np.sqrt(np.mean(sd[:, 2] ** 2)):.2f}"
        f" m (closed form {np.sqrt(np.mean(expected**2)):.2f} m, f exact "
        f"{np.sqrt(np.mean(sd_est[:, 2] ** 2)):.3f} m)"
    )
    np.testing.assert_allclose(sd[:, 2], expected, rtol=0.15)
    ratio = float(np.sqrt(np.mean((err_z / sd[:, 2]) ** 2)))
    assert 0.7 <= ratio <= 1.4, ratio
    assert float(np.sqrt(np.mean((err_z / sd_est[:, 2]) ** 2))) > 5  # the trap this avoids
    # The planimetric centres and the attitudes barely depend on f: their sigmas grow little.
    assert np.all(sd[:, :2] <= 1.5 * sd_est[:, :2] + 0.02)
    # The ground points stay tied to the control whatever f: their sigmas stay honest.
    assert r.covariance_points is not None
    tie = np.flatnonzero(np.asarray(p.point_role) == 0)
    err_p = r.points[tie] - b.true_points[tie]
    sd_p = np.sqrt(np.diagonal(r.covariance_points[tie], axis1=1, axis2=2))
    ratio_p = np.sqrt(np.mean((err_p / sd_p) ** 2, axis=0))
    print(f"tie points: RMS error / sigma X Y Z {ratio_p.round(2)}")
    assert np.all((ratio_p >= 0.6) & (ratio_p <= 1.5)), ratio_p


def test_focal_length_is_estimated_where_relief_determines_it() -> None:
    """The same camera over 140 m of relief at 300 m (and 3 deg tilts): f is determined and
    estimated (not held) within 3 sigma of the truth."""
    b, k1 = consumer_block(3, relief=140.0)
    p = distorted(b, k1, calibration_prior_sigma=[[0.9, 0.3, 0.3] + [np.inf] * 5])
    r = adjust(p, AdjustmentOptions(blunder_detection=False, self_calibration=ALL))
    assert r.calibration_held is not None
    assert not r.calibration_held.any(), r.warnings
    assert r.calibration is not None
    assert r.calibration_sigma is not None
    assert abs(r.calibration[0, 0] - 30.0) < 3 * r.calibration_sigma[0, 0]


def test_user_held_parameters_and_prior_validation() -> None:
    b = simulate_block(rng_seed=4, strips=1, images_per_strip=3, control=6)
    p = b.problem
    sig = np.full((1, 8), np.inf)
    sig[0, 0] = 0.0  # f held
    q = dataclasses.replace(p, calibration_prior_sigma=sig)
    r = adjust(q, AdjustmentOptions(blunder_detection=False, self_calibration=("focal", "radial")))
    assert r.calibration_estimated is not None
    assert (
        r.calibration_estimated[0].tolist() == [False, False, False, True, True, True] + [False] * 2
    )
    assert r.calibration is not None
    assert r.calibration[0, 0] == p.focal_mm[0]
    fields = {f.name: getattr(p, f.name) for f in dataclasses.fields(p)}
    with pytest.raises(ShapeMismatch, match="calibration_prior_sigma: must be >= 0"):
        problem_from_arrays(**{**fields, "calibration_prior_sigma": -sig})
    with pytest.raises(ShapeMismatch, match=r"calibration_prior: expected shape \(1, 8\)"):
        problem_from_arrays(**{**fields, "calibration_prior": np.zeros((2, 3))})
    bad = np.array(p.calibration_prior)
    bad[0, 4] = np.nan
    with pytest.raises(NonFiniteInput, match="calibration_prior: not finite at camera '#0', K2"):
        problem_from_arrays(**{**fields, "calibration_prior": bad})


def _residual_vector(
    x: np.ndarray, p: BundleProblem, r0: float, prior_sigma: np.ndarray, est: np.ndarray
) -> np.ndarray:
    """Whitened residuals of all observations as a function of all unknowns, from the
    model of ``_kernels._design``'s docstring (written independently of the solver)."""
    k, n = p.n_images, p.n_points
    C = x[: 3 * k].reshape(k, 3)
    A = x[3 * k : 6 * k].reshape(k, 3)
    X = x[6 * k : 6 * k + 3 * n].reshape(n, 3)
    q = np.array(p.calibration_prior[0])
    q[est] = x[6 * k + 3 * n :]
    R = rotation_matrix(A[:, 0], A[:, 1], A[:, 2])
    oi, op = p.obs_image, p.obs_point
    xb = project(object_xyz=X[op], position=C[oi], rotation=R[oi], focal_mm=q[0], allow_behind=True)
    u, v = xb[:, 0] / r0, xb[:, 1] / r0
    p2 = u * u + v * v
    rad = q[3] * p2 + q[4] * p2**2 + q[5] * p2**3
    comp = np.column_stack(
        [
            q[1] + xb[:, 0] + r0 * (u * rad + q[6] * (p2 + 2 * u * u) + 2 * q[7] * u * v),
            q[2] + xb[:, 1] + r0 * (v * rad + q[7] * (p2 + 2 * v * v) + 2 * q[6] * u * v),
        ]
    )
    parts = [((p.obs_mm - comp) / p.obs_sigma_mm).ravel()]
    ctrl = np.isfinite(p.control_sigma_m)
    parts.append(((p.control_xyz - X) / np.where(ctrl, p.control_sigma_m, 1.0))[ctrl])
    fin = np.isfinite(prior_sigma[0]) & est
    parts.append(((p.calibration_prior[0] - q) / np.where(fin, prior_sigma[0], 1.0))[fin])
    return np.concatenate(parts)


def test_calibration_covariance_matches_a_finite_difference_reference() -> None:
    """The calibration parameters' standard deviations, correlation matrix and correlations
    with the exterior orientation against ``sigma0^2 (J'J)^-1`` with ``J`` by central
    differences of the residual vector (the model coded independently above) at the
    solution: 1e-4 relative on the standard deviations, 1e-3 absolute on correlations."""
    b = simulate_block(
        rng_seed=6,
        strips=1,
        images_per_strip=4,
        tie_points_per_image=40,
        control=6,
        terrain_relief_m=300.0,
        tilt_sigma_deg=3.0,
    )
    p = b.problem
    sig = np.array([[0.5, 0.2, 0.2, np.inf, np.inf, np.inf, 0.01, 0.01]])
    p = dataclasses.replace(p, calibration_prior_sigma=sig)
    r = adjust(
        p,
        AdjustmentOptions(blunder_detection=False, self_calibration=ALL, hold_undetermined=False),
    )
    assert r.calibration is not None
    assert r.calibration_radius_mm is not None
    assert r.calibration_sigma is not None
    assert r.calibration_correlation is not None
    est = np.ones(8, dtype=bool)
    r0 = float(r.calibration_radius_mm[0])
    x = np.concatenate(
        [r.position.ravel(), r.angles.ravel(), r.points.ravel(), r.calibration[0][est]]
    )
    # Tie points unobserved (none here) would make J'J singular.
    J = np.empty((_residual_vector(x, p, r0, sig, est).size, x.size))
    for a in range(x.size):
        h = 1e-6 * max(1.0, abs(x[a])) if a < x.size - 8 else 1e-7
        e = np.zeros_like(x)
        e[a] = h
        J[:, a] = -(
            _residual_vector(x + e, p, r0, sig, est) - _residual_vector(x - e, p, r0, sig, est)
        ) / (2 * h)
    Q = np.linalg.inv(J.T @ J)
    cq = r.sigma0**2 * Q[-8:, -8:]
    sd = np.sqrt(np.diag(cq))
    np.testing.assert_allclose(r.calibration_sigma[0], sd, rtol=1e-4)
    np.testing.assert_allclose(r.calibration_correlation[0], cq / np.outer(sd, sd), atol=1e-3)
    # Correlation of f with each image's Z0 and with the mean Z0 of the four images.
    k = p.n_images
    z0 = 2 + 3 * np.arange(k)
    f_col = Q.shape[0] - 8
    single = Q[f_col, z0] / np.sqrt(Q[f_col, f_col] * Q[z0, z0])
    mean = Q[f_col, z0].mean() / np.sqrt(Q[f_col, f_col] * Q[np.ix_(z0, z0)].mean())
    got = {
        (c.element, c.image): c.correlation
        for c in r.calibration_exterior_correlations
        if c.parameter == "f"
    }
    common = [v for (e, img), v in got.items() if img is None]
    assert ("Z0", None) in got, got
    assert got[("Z0", None)] == pytest.approx(mean, abs=1e-3)
    assert max(abs(v) for v in common) == pytest.approx(abs(mean), abs=1e-3)
    one = next((e, img, v) for (e, img), v in got.items() if img is not None)
    if one[0] == "Z0":
        i = p.image_names.index(one[1])
        assert one[2] == pytest.approx(single[i], abs=1e-3)
    assert np.abs(single).max() <= abs(one[2]) + 1e-3


def test_a_crawl_statistically_at_the_minimum_converges(monkeypatch: pytest.MonkeyPatch) -> None:
    """The crawl of the test above, judged by the statistical stop (solver._Solver.run): its
    remaining cost decrease at the crawl verdict is 9.5 sigma0^2 (about 3 sigma from the
    minimum), so at the default 0.1 sigma it still fails (above); with the tolerance opened
    to 3.5 sigma the same run converges at the verdict, says so in the warnings, and every
    parameter is within 3.5 of its sigma of the minimum that 100 iterations reach (the
    Mahalanobis bound holds for every linear function: f and each Z0 checked)."""
    from service.photogrammetry.bundle import solver as solver_module

    b, k1 = consumer_block(1)
    p = distorted(b, k1, focal_mm=[30.3])
    o = AdjustmentOptions(
        blunder_detection=False, self_calibration=ALL, hold_undetermined=False, max_iterations=30
    )
    full = adjust(p, dataclasses.replace(o, max_iterations=100))
    monkeypatch.setattr(solver_module, "CRAWL_STATISTICAL_TOLERANCE", 3.5)
    r = adjust(p, o)
    assert r.converged
    assert r.iterations < full.iterations
    assert any("sigma of the minimum" in w for w in r.warnings), r.warnings
    assert r.calibration is not None
    assert full.calibration is not None
    assert r.covariance_calibration is not None
    assert r.covariance_exterior is not None
    s_f = np.sqrt(r.covariance_calibration[0, 0, 0])
    assert abs(r.calibration[0, 0] - full.calibration[0, 0]) <= 3.5 * s_f
    s_z = np.sqrt(r.covariance_exterior[:, 2, 2])
    assert np.all(np.abs(r.position[:, 2] - full.position[:, 2]) <= 3.5 * s_z)
    print(
        f"stopped at {r.iterations} (full {full.iterations}): f {r.calibration[0, 0]:.3f} vs "
        f"{full.calibration[0, 0]:.3f} (sigma {s_f:.3f}), Z0 max "
        f"{np.max(np.abs(r.position[:, 2] - full.position[:, 2]) / s_z):.2f} sigma"
    )


def test_a_parameter_the_block_adds_little_to_is_held_at_its_prior() -> None:
    """f with a 1 um prior on a block that determines it to about 30 um (300 m relief, 3 deg
    tilts): the posterior sigma is over 0.9 of the prior's, so f is held and named; K1 with
    a wide prior stays estimated."""
    b = simulate_block(
        rng_seed=21, strips=3, images_per_strip=5, terrain_relief_m=300, tilt_sigma_deg=3.0
    )
    sig = np.array([[0.001, np.inf, np.inf, 1.0, np.inf, np.inf, np.inf, np.inf]])
    p = dataclasses.replace(b.problem, calibration_prior_sigma=sig)
    r = adjust(p, AdjustmentOptions(blunder_detection=False, self_calibration=("focal", "radial")))
    assert r.calibration_held is not None
    assert r.calibration_held[0].tolist() == [True] + [False] * 7
    assert any("f is not determined" in w and "adds little" in w for w in r.warnings)
    assert r.calibration_estimated is not None
    assert r.calibration_estimated[0, 3:6].all()
    held = [c for c in r.calibration_exterior_correlations if c.element == "prior"]
    assert len(held) == 1
    assert held[0].correlation > 0.9  # the ratio of the sigmas


@pytest.mark.parametrize("seed", [2, 6])
def test_principal_point_along_the_attitudes_converges(seed: int) -> None:
    """A small consumer block like the pipeline's (2 x 4 images of a 5.5 mm camera at 120 m
    over 3 m of relief, 6 control points, 0.2 px noise): f held at its prior, the principal
    point (30, -20 um off the start) with a prior of 1.5 % of the sensor, the distortion with
    wide priors. The principal point goes with the attitudes and the positions (a weak
    direction of the reduced system); the damping of the calibration must fall as the
    predicted decrease says: converged in at most 16 iterations (14 here; before, the gain
    ratio of the calibration steps was about 0.8 and seed 6 stopped crawling at iteration 10,
    seed 2 took 19), the principal point within 3 sigma of the truth."""
    b = simulate_block(
        rng_seed=seed,
        strips=2,
        images_per_strip=4,
        focal_mm=5.5,
        format_mm=(4.6, 6.2),
        pixel_mm=0.0069,
        flying_height_m=120.0,
        terrain_mean_m=0.0,
        terrain_relief_m=3.0,
        tilt_sigma_deg=1.0,
        image_sigma_mm=0.0069 * 0.2,
        control=6,
        tie_points_per_image=300,
        initial_points="intersect",
        initial_position_sigma_m=0.5,
        initial_angle_sigma_deg=0.5,
        principal_point_mm=(0.03, -0.02),
    )
    fields = {f.name: getattr(b.problem, f.name) for f in dataclasses.fields(b.problem)}
    fields.pop("calibration_prior")
    fields.pop("calibration_start")
    fields.update(
        focal_mm=[5.5],
        principal_point_mm=[[0.0, 0.0]],
        calibration_prior_sigma=[[0.0, 0.093, 0.093, 0.25, 0.25, 0.25, 0.025, 0.025]],
    )
    r = adjust(
        problem_from_arrays(**fields),
        AdjustmentOptions(blunder_detection=False, self_calibration=ALL),
    )
    assert r.converged
    assert r.iterations <= 16, r.iterations
    assert r.calibration is not None
    assert r.calibration_sigma is not None
    err = r.calibration[0, 1:3] - np.array([0.03, -0.02])
    assert np.all(np.abs(err) < 3 * r.calibration_sigma[0, 1:3]), (err, r.calibration_sigma)
    assert 0.8 < r.sigma0 < 1.2
