"""The pycolmap/Ceres baseline on synthetic blocks: truth recovered, costs and gauge as documented.

References: the simulated truth (noise-free blocks), our collinearity equations for the cost,
a dense numpy normal-matrix inverse with COLMAP's gauge constraints for the covariances.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from bench.ceres_baseline import align_scale, solve_ceres
from service.photogrammetry.bundle.problem import problem_from_arrays
from service.photogrammetry.collinearity import project, project_with_jacobians
from service.photogrammetry.errors import ShapeMismatch, TooFewPoints
from service.photogrammetry.rotation import (
    cam_from_world_from_rotation,
    rotation_derivatives,
    rotation_matrix,
)
from service.synthetic.simulate import simulate_block

pytestmark = pytest.mark.slow

PP = (0.01, -0.015)  # a principal point off the centre checks the pixel conversion


def _block(seed: int, noise: bool, **kw):  # type: ignore[no-untyped-def]
    return simulate_block(
        rng_seed=seed, image_noise=noise, control="none", principal_point_mm=PP, **kw
    )


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama (1991): dst ~ s Q src + T."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    Q = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a * a).sum(1).mean())
    return s, Q, md - s * Q @ ms


def _t(angles: np.ndarray, C: np.ndarray, origin: np.ndarray) -> np.ndarray:
    R_cw = cam_from_world_from_rotation(rotation_matrix(*angles))
    return np.asarray(-R_cw @ (C - origin))


def _vpv(problem, position, angles, points) -> float:  # type: ignore[no-untyped-def]
    R = rotation_matrix(angles[:, 0], angles[:, 1], angles[:, 2])
    oi, op = problem.obs_image, problem.obs_point
    xy = project(
        object_xyz=points[op], position=position[oi], rotation=R[oi], focal_mm=152.0,
        principal_point_mm=PP,
    )  # fmt: skip
    return float((((problem.obs_mm - xy) / problem.obs_sigma_mm) ** 2).sum())


@pytest.mark.parametrize("settings", ["pycolmap", "ceres"])
def test_noise_free_block_recovers_the_truth_up_to_the_gauge(settings: str) -> None:
    b = _block(21, noise=False)
    p = b.problem
    r = solve_ceres(problem=p, settings=settings)  # type: ignore[arg-type]
    assert r.termination == "CONVERGENCE"
    assert r.initial_cost > 1e6
    rms_px = np.sqrt(2 * r.final_cost / (2 * p.n_observations))
    assert rms_px < 1e-5  # zero up to the stopping rule (Ceres' defaults stop at ~5e-7 px)
    # gauge: image 0 exactly at its start, t_1[d] exactly at its start
    assert_allclose(r.position[0], p.position[0], atol=1e-9)
    assert_allclose(r.angles[0], p.angles[0], atol=1e-12)
    d = r.gauge.scale_component
    assert d == 0  # strips along X, kappa ~ 0
    assert _t(r.angles[1], r.position[1], r.gauge.origin)[d] == pytest.approx(
        r.gauge.scale_value, abs=1e-9
    )
    assert r.gauge.scale_value == pytest.approx(_t(p.angles[1], p.position[1], p.position[0])[d])
    # up to a similarity, the truth (1e-9 relative to the ~3 km block)
    src = np.concatenate([r.position, r.points])
    dst = np.concatenate([b.true_position, b.true_points])
    s, Q, T = _similarity(src, dst)
    assert_allclose((s * src @ Q.T + T), dst, atol=3e-6)
    R_sol = rotation_matrix(r.angles[:, 0], r.angles[:, 1], r.angles[:, 2])
    R_true = rotation_matrix(*b.true_angles.T)
    assert_allclose(Q @ R_sol, R_true, atol=1e-9)


def test_cost_is_half_our_vpv_and_both_settings_reach_the_same_minimum() -> None:
    b = _block(22, noise=True)
    p = b.problem
    rp = solve_ceres(problem=p, settings="pycolmap")
    rc = solve_ceres(problem=p, settings="ceres")
    for r in (rp, rc):
        assert r.threads_used == 2
        assert r.linear_solver == "SPARSE_SCHUR"
        assert r.pixel_mm == 0.003
        # v'Pv = 2 cost when the pixel is the image sigma
        assert _vpv(p, r.position, r.angles, r.points) == pytest.approx(2 * r.final_cost, rel=1e-9)
        assert _vpv(p, p.position, p.angles, p.points) == pytest.approx(
            2 * r.initial_cost, rel=1e-9
        )
    assert rc.final_cost == pytest.approx(rp.final_cost, rel=1e-6)
    assert_allclose(rc.position, rp.position, atol=1e-3)
    assert_allclose(rc.points, rp.points, atol=1e-3)
    # sigma0 of the free network: redundancy 2m - (6k - 7) - 3n
    dof = 2 * p.n_observations - (6 * p.n_images - 7) - 3 * p.n_points
    assert 2 * rp.final_cost / dof == pytest.approx(1.0, abs=4 * np.sqrt(2 / dof))
    # another pixel size: same solution, cost scaled by (sigma / pixel)^2
    r2 = solve_ceres(problem=p, settings="pycolmap", pixel_mm=0.006)
    assert r2.final_cost == pytest.approx(rp.final_cost / 4, rel=1e-6)
    assert_allclose(r2.points, rp.points, atol=1e-4)


def test_align_scale_recovers_a_scale_about_image_0() -> None:
    rng = np.random.default_rng(5)
    C = rng.normal(0, 100, (6, 3))
    X = rng.normal(0, 100, (50, 3))
    s, C2, X2 = align_scale(
        centre=C[0], position=C[0] + (C - C[0]) / 1.001, points=C[0] + (X - C[0]) / 1.001,
        reference_position=C, reference_points=X,
    )  # fmt: skip
    assert s == pytest.approx(1.001, rel=1e-12)
    assert_allclose(C2, C, atol=1e-9)
    assert_allclose(X2, X, atol=1e-9)


def _dense_covariance(p, r) -> np.ndarray:  # type: ignore[no-untyped-def]
    """(J'PJ)^-1 with image 0 fixed and COLMAP's constraint on t_1[d], bordered system."""
    k, n = p.n_images, p.n_points
    oi, op = p.obs_image, p.obs_point
    jac = project_with_jacobians(
        object_xyz=r.points[op], position=r.position[oi], angles=r.angles[oi], focal_mm=152.0,
        principal_point_mm=PP,
    )  # fmt: skip
    m = oi.size
    A = np.zeros((2 * m, 6 * k + 3 * n))
    rows = np.arange(2 * m).reshape(m, 2)
    for c in range(6):
        A[rows, (6 * oi + c)[:, None]] = jac.d_exterior[:, :, c]
    for c in range(3):
        A[rows, (6 * k + 3 * op + c)[:, None]] = jac.d_point[:, :, c]
    A /= p.obs_sigma_mm.reshape(-1)[:, None]
    keep = np.arange(6, 6 * k + 3 * n)  # image 0 fixed
    N = A[:, keep].T @ A[:, keep]
    # COLMAP's scale constraint: t_1[d] = -(F R_1^T (C_1 - o))[d] constant
    d = r.gauge.scale_component
    F = np.diag([1.0, -1.0, -1.0])
    R1 = rotation_matrix(*r.angles[1])
    dC = r.position[1] - r.gauge.origin
    g = np.zeros(keep.size)
    g[:3] = -(F @ R1.T)[d]
    for a, dR in enumerate(rotation_derivatives(*r.angles[1])):
        g[3 + a] = -(F @ dR.T @ dC)[d]
    B = np.zeros((keep.size + 1, keep.size + 1))
    B[:-1, :-1] = N
    B[-1, :-1] = g
    B[:-1, -1] = g
    Q = np.linalg.inv(B)[: 6 * (k - 1), : 6 * (k - 1)]
    return np.stack([Q[6 * i : 6 * i + 6, 6 * i : 6 * i + 6] for i in range(k - 1)])


def test_exterior_covariances_match_a_dense_reference() -> None:
    b = _block(23, noise=True, strips=2, images_per_strip=3, tie_points_per_image=40)
    p = b.problem
    r = solve_ceres(problem=p, settings="ceres", covariance=True)
    assert r.exterior_covariance is not None
    assert r.covariance_time_s is not None
    ref = _dense_covariance(p, r)
    ours = r.exterior_covariance[1:]
    assert np.all(r.exterior_covariance[0] == 0)
    sd_ref = np.sqrt(np.diagonal(ref, axis1=1, axis2=2))
    sd = np.sqrt(np.diagonal(ours, axis1=1, axis2=2))
    assert_allclose(sd, sd_ref, rtol=1e-4)  # the half-angle factor 2 would be off by 100 %
    corr = ours / np.sqrt(sd[:, :, None] ** 2 * sd[:, None, :] ** 2)
    corr_ref = ref / np.sqrt(sd_ref[:, :, None] ** 2 * sd_ref[:, None, :] ** 2)
    assert_allclose(corr, corr_ref, atol=1e-4)
    # image 1 is rank 5: its constrained direction has no variance
    assert np.linalg.matrix_rank(ours[0], tol=1e-12 * np.abs(ours[0]).max()) == 5


def test_bad_problems_are_refused_by_name() -> None:
    b = simulate_block(rng_seed=24, control="corners")
    with pytest.raises(ShapeMismatch, match="control"):
        solve_ceres(problem=b.problem)
    r = solve_ceres(problem=b.problem, control_as_tie=True, max_iterations=3)
    assert r.in_adjustment.all()
    g = simulate_block(rng_seed=24, control="none", gnss_sigma_m=0.1)
    with pytest.raises(ShapeMismatch, match="GNSS"):
        solve_ceres(problem=g.problem)
    p = _block(25, noise=True).problem
    sig = np.array(p.obs_sigma_mm)
    sig[0] = 0.004
    fields = {f: getattr(p, f) for f in p.__dataclass_fields__}
    fields["obs_sigma_mm"] = sig
    for f in ("gnss_image", "gnss_xyz", "gnss_sigma_m", "imu_image", "imu_angles", "imu_sigma_rad"):
        fields.pop(f)
    with pytest.raises(ShapeMismatch, match="obs_sigma_mm"):
        solve_ceres(problem=problem_from_arrays(**fields))
    one = np.ones(p.n_observations, bool)
    one[1:] = p.obs_point[1:] != p.obs_point[0]  # point 0 keeps a single observation
    fields["obs_sigma_mm"] = p.obs_sigma_mm[one]
    for f in ("obs_image", "obs_point", "obs_mm", "obs_mm_per_px"):
        fields[f] = getattr(p, f)[one]
    with pytest.raises(TooFewPoints, match="point"):
        solve_ceres(problem=problem_from_arrays(**fields))
