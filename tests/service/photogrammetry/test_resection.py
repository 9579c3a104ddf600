"""Space resection: OpenCV and pycolmap as references, hand-made known values, a sweep of
headings, tilts, heights and relief without initial values, honest statistics, bad inputs."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from service.photogrammetry.collinearity import project
from service.photogrammetry.errors import (
    DegenerateConfiguration,
    NoConvergence,
    NonFiniteInput,
    ShapeMismatch,
    TooFewPoints,
)
from service.photogrammetry.resection import resect
from service.photogrammetry.rotation import (
    angles_from_matrix,
    cam_from_world_from_rotation,
    rotation_from_cam_from_world,
    rotation_matrix,
)

F = 152.0
PP = np.array([0.012, -0.008])  # principal point (mm)
PIXEL = 0.004  # mm, for the OpenCV / pycolmap pixel cameras
SIZE_PX = 57500  # a 230 mm square format
#: Map-like coordinates (S-JTSK / Krovak East North near Prague) to exercise the reduction.
ORIGIN = np.array([-743000.0, -1043000.0, 300.0])


def _scene(
    rng: np.random.Generator,
    *,
    n: int,
    kappa: float,
    tilt: float,
    azimuth: float,
    height: float,
    relief: float,
    noise: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An aerial image: n points seen inside the 230 mm format on ground of the given relief.

    The tilt (rad) is split into omega and phi by the azimuth; ground heights are uniform in
    ``[0, relief * height]`` above the datum, ``height`` above it the camera.
    """
    R = rotation_matrix(tilt * np.cos(azimuth), tilt * np.sin(azimuth), kappa)
    C = ORIGIN + np.array([rng.uniform(-2000, 2000), rng.uniform(-2000, 2000), height])
    xy_true = rng.uniform(-105, 105, (n, 2)) + PP
    p = np.column_stack([xy_true - PP, np.full(n, -F)])
    d = p @ R.T
    Z = ORIGIN[2] + rng.uniform(0, relief * height, n)
    X = C + ((Z - C[2]) / d[:, 2])[:, None] * d
    xy = project(object_xyz=X, position=C, rotation=R, focal_mm=F, principal_point_mm=PP)
    return xy + rng.normal(0, noise, xy.shape), X, C, R


def _random_scene(
    rng: np.random.Generator, n: int, noise: float = 0.0, relief: float = 0.2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return _scene(
        rng,
        n=n,
        kappa=rng.uniform(-np.pi, np.pi),
        tilt=np.deg2rad(rng.uniform(0, 20)),
        azimuth=rng.uniform(0, 2 * np.pi),
        height=1500.0,
        relief=relief,
        noise=noise,
    )


def _pixels(xy: np.ndarray) -> np.ndarray:
    """Image mm -> OpenCV/COLMAP pixels: x right, y down, origin at the format corner."""
    return np.column_stack([SIZE_PX / 2 + xy[:, 0] / PIXEL, SIZE_PX / 2 - xy[:, 1] / PIXEL])


K = np.array(
    [
        [F / PIXEL, 0.0, SIZE_PX / 2 + PP[0] / PIXEL],
        [0.0, F / PIXEL, SIZE_PX / 2 - PP[1] / PIXEL],
        [0.0, 0.0, 1.0],
    ]
)


def _from_cv(rvec: np.ndarray, tvec: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, ...]:
    """OpenCV pose (object -> camera, x right, y down, z forward) -> centre and our R."""
    R_cw = cv2.Rodrigues(rvec)[0]
    return origin - R_cw.T @ tvec.ravel(), rotation_from_cam_from_world(R_cw)


# --------------------------------------------------------------------------- known values


def test_nadir_flat_grid_gives_zero_angles() -> None:
    # Nadir image (R = I) over a flat grid: x' = f dX / H, y' = f dY / H by hand.
    g = np.arange(-600.0, 601.0, 300.0)
    X = np.array([(x, y, 250.0) for x in g for y in g]) + [1000.0, 2000.0, 0.0]
    C = np.array([1100.0, 1950.0, 1770.0])
    H = C[2] - 250.0
    xy = F * (X[:, :2] - C[:2]) / H
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F)
    assert_allclose(res.angles, 0.0, atol=1e-12)
    assert_allclose(res.rotation, np.eye(3), atol=1e-12)
    assert_allclose(res.position, C, rtol=0, atol=1e-8)
    assert res.dof == 2 * 25 - 6
    assert res.sigma0 < 1e-9
    assert not res.ambiguous


def test_kappa_90_swaps_the_axes() -> None:
    # R = Rz(90 deg): image x' runs along object +Y, image y' along object -X, so by hand
    # x' = f dY / H and y' = -f dX / H.
    g = np.arange(-400.0, 401.0, 200.0)
    X = np.array([(x, y, 0.0) for x in g for y in g])
    C = np.array([30.0, -20.0, 900.0])
    xy = np.column_stack([F * (X[:, 1] - C[1]), -F * (X[:, 0] - C[0])]) / C[2]
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F)
    assert_allclose(res.angles, [0.0, 0.0, np.pi / 2], atol=1e-12)
    assert_allclose(res.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert_allclose(res.position, C, atol=1e-9)


# --------------------------------------------------------------------------- references


@pytest.mark.parametrize("method", [cv2.SOLVEPNP_ITERATIVE, cv2.SOLVEPNP_SQPNP])
@pytest.mark.parametrize("relief", [0.0, 0.2])
@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_against_opencv_solvepnp(method: int, relief: float, noise: float) -> None:
    rng = np.random.default_rng(100 + int(1000 * relief) + int(1000 * noise) + method)
    xy, X, C, _R = _random_scene(rng, 20, noise=noise, relief=relief)
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    o = X.mean(axis=0)  # OpenCV gets local coordinates; we get the map coordinates
    ok, rvec, tvec = cv2.solvePnP(X - o, _pixels(xy), K, None, flags=method)
    assert ok
    # SQPnP minimises an object-space error, not the image residuals: polish it (and the
    # ITERATIVE result, whose LM stops at a loose tolerance) by OpenCV's own LM.
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-15)
    rvec, tvec = cv2.solvePnPRefineLM(X - o, _pixels(xy), K, None, rvec, tvec, criteria=criteria)
    C_cv, R_cv = _from_cv(rvec, tvec, o)
    if noise == 0:
        assert_allclose(res.position, C, rtol=0, atol=1e-6)
        assert_allclose(C_cv, C, rtol=0, atol=1e-6)
        assert_allclose(res.rotation, R_cv, atol=1e-10)
    else:
        # The same least-squares minimum; far below the precision (several cm, 1e-4 rad).
        assert_allclose(res.position, C_cv, rtol=0, atol=1e-4)
        assert_allclose(res.rotation, R_cv, atol=1e-7)
        assert np.all(np.abs(res.position - C_cv) < 1e-3 * res.std[:3])
    assert_allclose(cam_from_world_from_rotation(res.rotation), cv2.Rodrigues(rvec)[0], atol=1e-7)


@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_against_pycolmap_absolute_pose(noise: float) -> None:
    rng = np.random.default_rng(7 + int(noise * 1000))
    xy, X, C, _R = _random_scene(rng, 20, noise=noise)
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    camera = pycolmap.Camera(
        model="PINHOLE", width=SIZE_PX, height=SIZE_PX, params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    )
    # COLMAP's pixel centre convention (+0.5) does not matter: cx, cy are ours.
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = 50.0  # px; the noise is 1.25 px, keep every point an inlier
    est.ransac.random_seed = 0
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.gradient_tolerance = 1e-14
    ref.max_num_iterations = 200
    ref.loss_function_scale = 1e6  # px: the Cauchy loss becomes plain least squares
    o = X.mean(axis=0)
    out = pycolmap.estimate_and_refine_absolute_pose(_pixels(xy), X - o, camera, est, ref)
    assert out is not None
    assert out["num_inliers"] == len(X)
    pose = out["cam_from_world"]
    R_cw = pose.rotation.matrix()
    C_colmap = o - R_cw.T @ pose.translation
    if noise == 0:
        assert_allclose(res.position, C, rtol=0, atol=1e-6)
        assert_allclose(C_colmap, C, rtol=0, atol=1e-6)
    else:
        # Ceres stops at its own tolerance: 2e-5 m measured, 0.03 % of a sigma.
        assert_allclose(res.position, C_colmap, rtol=0, atol=2e-4)
    assert_allclose(res.rotation, rotation_from_cam_from_world(R_cw), atol=1e-7)


def test_three_points_all_p3p_solutions_match_opencv() -> None:
    rng = np.random.default_rng(3)
    xy, X, C, R = _random_scene(rng, 3, relief=0.2)
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    o = X.mean(axis=0)
    _n_cv, rvecs, tvecs = cv2.solveP3P(X - o, _pixels(xy), K, None, flags=cv2.SOLVEPNP_P3P)
    poses = [_from_cv(r, t, o) for r, t in zip(rvecs, tvecs, strict=True)]
    # Keep OpenCV's solutions that see all three points in front of the camera, distinct.
    front = [(c, r) for c, r in poses if np.all(((X - c) @ r)[:, 2] < 0)]
    distinct: list[tuple[np.ndarray, np.ndarray]] = []
    for c, r in front:
        if not any(np.abs(c - c2).max() < 1e-3 for c2, _ in distinct):
            distinct.append((c, r))
    assert res.dof == 0
    assert res.n_solutions == len(distinct) >= 2
    assert res.ambiguous
    # The truth is one of them; we return the one with the least tilt (documented).
    assert any(np.abs(c - C).max() < 1e-6 for c, _ in distinct)
    tilts = [np.arccos(r[2, 2]) for _, r in distinct]
    c_best, r_best = distinct[int(np.argmin(tilts))]
    assert_allclose(res.position, c_best, rtol=0, atol=1e-6)
    assert_allclose(res.rotation, r_best, atol=1e-9)
    assert_allclose(res.residuals, 0.0, atol=1e-9)
    assert np.isnan(res.sigma0)
    assert np.all(np.isnan(res.covariance))
    assert np.all(np.isfinite(res.cofactor))
    # A start at the truth selects the truth, and the solutions are counted all the same.
    seeded = resect(
        image_mm=xy,
        object_xyz=X,
        focal_mm=F,
        principal_point_mm=PP,
        initial=(C, np.array(angles_from_matrix(R))),
    )
    assert_allclose(seeded.position, C, rtol=0, atol=1e-6)
    assert seeded.n_solutions == res.n_solutions


# --------------------------------------------------------------------------- sweep


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**32 - 1),
    kappa=st.floats(-np.pi, np.pi),
    tilt_deg=st.floats(0.0, 20.0),
    azimuth=st.floats(0.0, 2 * np.pi),
    height=st.floats(300.0, 3000.0),
    relief=st.sampled_from([0.0, 0.05, 0.2]),
    n=st.integers(4, 30),
)
def test_converges_without_initial_values(
    seed: int,
    kappa: float,
    tilt_deg: float,
    azimuth: float,
    height: float,
    relief: float,
    n: int,
) -> None:
    rng = np.random.default_rng(seed)
    xy, X, C, R = _scene(
        rng,
        n=n,
        kappa=kappa,
        tilt=np.deg2rad(tilt_deg),
        azimuth=azimuth,
        height=height,
        relief=relief,
    )
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    assert np.abs(res.position - C).max() <= 1e-6 * height
    assert_allclose(res.rotation, R, atol=1e-8)
    assert_allclose(res.residuals, 0.0, atol=1e-8)
    assert not res.ambiguous
    assert res.dof == 2 * n - 6


@pytest.mark.parametrize("kappa_deg", [-180.0, -135.0, -90.0, -1.0, 0.0, 45.0, 90.0, 179.9, 180.0])
@pytest.mark.parametrize(("tilt_deg", "relief"), [(0.0, 0.0), (20.0, 0.0), (20.0, 0.2)])
def test_headings_around_the_circle(kappa_deg: float, tilt_deg: float, relief: float) -> None:
    rng = np.random.default_rng(int(kappa_deg * 10) % 997)
    xy, X, C, R = _scene(
        rng,
        n=6,
        kappa=np.deg2rad(kappa_deg),
        tilt=np.deg2rad(tilt_deg),
        azimuth=1.0,
        height=800.0,
        relief=relief,
    )
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    assert np.abs(res.position - C).max() <= 1e-6 * 800.0
    assert_allclose(res.rotation, R, atol=1e-9)
    # kappa is reported in (-180, 180]: -180 comes back as +180.
    dk = (res.angles[2] - np.deg2rad(kappa_deg) + np.pi) % (2 * np.pi) - np.pi
    assert abs(dk) < 1e-9


def test_general_cameras_that_see_the_points() -> None:
    """Oblique and terrestrial poses (phi up to 80 deg, omega anywhere), points 5-200 m away."""
    rng = np.random.default_rng(21)
    for _ in range(100):
        angles = [rng.uniform(-np.pi, np.pi), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)]
        R = rotation_matrix(*angles)
        C = rng.normal(0, 100, 3)
        n = int(rng.integers(4, 12))
        p = np.column_stack([rng.uniform(-18, 18, (n, 2)), np.full(n, -35.0)])
        X = C + (p / np.linalg.norm(p, axis=1, keepdims=True) * rng.uniform(5, 200, (n, 1))) @ R.T
        xy = project(object_xyz=X, position=C, rotation=R, focal_mm=35.0)
        res = resect(image_mm=xy, object_xyz=X, focal_mm=35.0)
        assert_allclose(res.position, C, rtol=0, atol=1e-6 * 200)
        assert_allclose(res.rotation, R, atol=1e-8)


# --------------------------------------------------------------------------- statistics


@pytest.mark.parametrize(("n", "relief", "seed"), [(10, 0.0, 31), (20, 0.2, 32)])
def test_statistics_are_honest(n: int, relief: float, seed: int) -> None:
    """sigma0 recovers the noise; the covariance predicts the Monte-Carlo spread."""
    rng = np.random.default_rng(seed)
    sigma = 0.005  # mm
    _, X, C, R = _random_scene(rng, n, relief=relief)
    true = np.concatenate([C, angles_from_matrix(R)])
    xy0 = project(object_xyz=X, position=C, rotation=R, focal_mm=F, principal_point_mm=PP)
    trials = 200
    errors = np.empty((trials, 6))
    s0 = np.empty(trials)
    posterior = np.empty((trials, 6))
    for t in range(trials):
        res = resect(
            image_mm=xy0 + rng.normal(0, sigma, xy0.shape),
            object_xyz=X,
            focal_mm=F,
            principal_point_mm=PP,
        )
        errors[t] = np.concatenate([res.position, res.angles]) - true
        s0[t] = res.sigma0
        posterior[t] = res.std
    errors[:, 3:] = (errors[:, 3:] + np.pi) % (2 * np.pi) - np.pi  # kappa near +-180 deg
    assert abs(s0.mean() / sigma - 1) < 0.10
    spread = np.sqrt(np.mean(errors**2, axis=0))  # about the truth
    prior = sigma * np.sqrt(np.diag(res.cofactor))  # a priori (sigma known)
    assert np.all(np.abs(spread / prior - 1) < 0.15)
    # The a posteriori standard deviations (sigma0 from each trial) agree on average as well.
    assert np.all(np.abs(posterior.mean(axis=0) / spread - 1) < 0.15)


def test_weights_scale_sigma0_to_one() -> None:
    rng = np.random.default_rng(41)
    sigma = np.array([0.003, 0.006])  # different x and y precision
    _, X, C, R = _random_scene(rng, 15)
    xy0 = project(object_xyz=X, position=C, rotation=R, focal_mm=F, principal_point_mm=PP)
    W = np.tile(1 / sigma**2, (15, 1))
    s0 = [
        resect(
            image_mm=xy0 + rng.normal(0, sigma, xy0.shape),
            object_xyz=X,
            focal_mm=F,
            principal_point_mm=PP,
            weights=W,
        ).sigma0
        for _ in range(200)
    ]
    assert abs(np.mean(s0) - 1) < 0.10


def test_zero_weight_leaves_a_blunder_out() -> None:
    rng = np.random.default_rng(43)
    xy, X, _C, _R = _random_scene(rng, 12, noise=0.003)
    bad = xy.copy()
    bad[4] += [0.8, -1.1]  # a blunder of about 1 mm
    w = np.ones(12)
    w[4] = 0.0
    with_blunder = resect(image_mm=bad, object_xyz=X, focal_mm=F, principal_point_mm=PP, weights=w)
    without = resect(
        image_mm=np.delete(xy, 4, axis=0),
        object_xyz=np.delete(X, 4, axis=0),
        focal_mm=F,
        principal_point_mm=PP,
    )
    assert_allclose(with_blunder.position, without.position, rtol=0, atol=1e-6)
    assert_allclose(with_blunder.rotation, without.rotation, atol=1e-10)
    assert with_blunder.dof == without.dof == 2 * 11 - 6
    assert np.abs(with_blunder.residuals[4]).max() > 0.5  # the blunder shows in its residual


# --------------------------------------------------------------------------- initial values


def test_initial_values_skip_the_closed_form() -> None:
    rng = np.random.default_rng(51)
    xy, X, C, _R = _random_scene(rng, 10, noise=0.004)
    free = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP)
    start = (C + [30.0, -20.0, 40.0], np.array(free.angles) + 0.02)
    seeded = resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=PP, initial=start)
    assert_allclose(seeded.position, free.position, rtol=0, atol=1e-6)
    assert_allclose(seeded.rotation, free.rotation, atol=1e-10)
    assert seeded.iterations > 1
    with pytest.raises(NoConvergence, match="last step"):
        resect(
            image_mm=xy,
            object_xyz=X,
            focal_mm=F,
            principal_point_mm=PP,
            initial=start,
            max_iterations=2,
        )
    looking_up = (C, np.array([np.pi, 0.0, 0.0]))
    with pytest.raises(DegenerateConfiguration, match="behind"):
        resect(image_mm=xy, object_xyz=X, focal_mm=F, initial=looking_up)
    with pytest.raises(ShapeMismatch, match="initial"):
        resect(image_mm=xy, object_xyz=X, focal_mm=F, initial=(C, [0.0, 0.0]))


# --------------------------------------------------------------------------- bad input


def test_bad_inputs_raise_their_errors() -> None:
    rng = np.random.default_rng(61)
    xy, X, _, _ = _random_scene(rng, 6)
    with pytest.raises(TooFewPoints, match="2 points"):
        resect(image_mm=xy[:2], object_xyz=X[:2], focal_mm=F)
    line = np.column_stack([np.linspace(0, 100, 6), 2 * np.linspace(0, 100, 6), np.zeros(6)])
    with pytest.raises(DegenerateConfiguration, match="object_xyz: the points are collinear"):
        resect(image_mm=xy, object_xyz=line, focal_mm=F)
    with pytest.raises(DegenerateConfiguration, match="coincide"):
        resect(image_mm=xy, object_xyz=np.tile(X[0], (6, 1)), focal_mm=F)
    with pytest.raises(DegenerateConfiguration, match="image_mm: the points are collinear"):
        resect(image_mm=np.column_stack([xy[:, 0], 0.5 * xy[:, 0]]), object_xyz=X, focal_mm=F)
    nan_xy = xy.copy()
    nan_xy[3, 1] = np.nan
    with pytest.raises(NonFiniteInput, match=r"image_mm.*\(3, 1\)"):
        resect(image_mm=nan_xy, object_xyz=X, focal_mm=F)
    nan_X = X.copy()
    nan_X[2, 0] = np.inf
    with pytest.raises(NonFiniteInput, match="object_xyz"):
        resect(image_mm=xy, object_xyz=nan_X, focal_mm=F)
    with pytest.raises(ShapeMismatch, match="differ in length"):
        resect(image_mm=xy, object_xyz=X[:5], focal_mm=F)
    with pytest.raises(ShapeMismatch, match="image_mm"):
        resect(image_mm=X, object_xyz=X, focal_mm=F)
    with pytest.raises(ShapeMismatch, match="focal_mm"):
        resect(image_mm=xy, object_xyz=X, focal_mm=-F)
    with pytest.raises(ShapeMismatch, match="principal_point_mm"):
        resect(image_mm=xy, object_xyz=X, focal_mm=F, principal_point_mm=[0.0, 0.0, 0.0])
    with pytest.raises(ShapeMismatch, match="weights"):
        resect(image_mm=xy, object_xyz=X, focal_mm=F, weights=np.ones(5))
    with pytest.raises(TooFewPoints, match="weights"):
        resect(image_mm=xy, object_xyz=X, focal_mm=F, weights=[1, 1, 0, 0, 0, 0])
    # Mutually orthogonal rays need an acute triangle (s1^2 = (b^2 + c^2 - a^2) / 2 > 0 by the
    # law of cosines); an obtuse one leaves no pose with the points in front of the camera.
    r2, r15 = F * np.sqrt(2), F * np.sqrt(1.5)
    orthogonal = np.array([[r2, 0.0], [-r2 / 2, r15], [-r2 / 2, -r15]])
    obtuse = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0], [-50.0, 10.0, 0.0]])
    with pytest.raises(DegenerateConfiguration, match="in front"):
        resect(image_mm=orthogonal, object_xyz=obtuse, focal_mm=F)


def test_result_is_frozen_and_read_only() -> None:
    rng = np.random.default_rng(71)
    xy, X, _, _ = _random_scene(rng, 8, noise=0.003)
    res = resect(image_mm=xy, object_xyz=X, focal_mm=F)
    for arr in (res.position, res.rotation, res.angles, res.residuals, res.covariance, res.std):
        assert not arr.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.sigma0 = 1.0  # type: ignore[misc]
    assert res.position.shape == (3,)
    assert res.rotation.shape == (3, 3)
    assert res.residuals.shape == (8, 2)
    assert res.covariance.shape == (6, 6)
    assert_allclose(res.covariance, res.covariance.T)
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0)
