"""Synthetic blocks: the truth is self-consistent and the block is what was asked for.

References: OpenCV's projectPoints (through the COLMAP pose conversion) for the observations,
the inverse collinearity equations for footprints and GSD, plain counting for overlaps and
tracks, sample statistics for the noise.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.collinearity import image_to_object
from service.photogrammetry.errors import ShapeMismatch
from service.photogrammetry.rotation import cam_from_world_from_rotation, rotation_matrix
from service.synthetic.simulate import USABLE, large_block, simulate_block


def _cv2_project(X: np.ndarray, C: np.ndarray, angles: np.ndarray, f: float, pp) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Image mm by OpenCV: COLMAP camera (x right, y down), then y' = -y."""
    R_cw = cam_from_world_from_rotation(rotation_matrix(*angles))
    rvec, _ = cv2.Rodrigues(R_cw)
    K = np.array([[f, 0, pp[0]], [0, f, -pp[1]], [0, 0, 1.0]])
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, -R_cw @ C, K, None)
    uv = uv.reshape(-1, 2)
    return np.column_stack([uv[:, 0], -uv[:, 1]])


def test_noise_free_observations_reproject_exactly() -> None:
    b = simulate_block(
        rng_seed=3, image_noise=False, check_points=4, principal_point_mm=(0.02, -0.01)
    )
    p = b.problem
    assert_array_equal(p.obs_mm, b.true_image_mm)
    for i in range(p.n_images):
        sel = p.obs_image == i
        ref = _cv2_project(
            b.true_points[p.obs_point[sel]],
            b.true_position[i],
            b.true_angles[i],
            152.0,
            (0.02, -0.01),
        )
        assert_allclose(p.obs_mm[sel], ref, atol=1e-9)  # mm; float64 rounding only
    # every observation inside the usable format, and each point in >= 2 different images
    assert np.all(np.abs(p.obs_mm - (0.02, -0.01)) < USABLE * 230.0)
    assert np.all(b.track_length >= 2)
    pairs = np.unique(np.column_stack([p.obs_point, p.obs_image]), axis=0)
    assert pairs.shape[0] == p.n_observations  # no point twice in one image


def test_image_noise_has_the_stated_sigma() -> None:
    b = simulate_block(rng_seed=4, strips=3, images_per_strip=6, image_sigma_mm=0.004)
    e = b.problem.obs_mm - b.true_image_mm
    m = e.size  # ~ 5000: sample sigma within ~3 % at 3 standard errors
    assert abs(e.std() / 0.004 - 1.0) < 3.0 / np.sqrt(2 * m)
    assert abs(e.mean()) < 3.0 * 0.004 / np.sqrt(m)
    assert_allclose(b.problem.obs_sigma_mm, 0.004)


def test_gsd_and_footprint_by_inverse_collinearity() -> None:
    b = simulate_block(
        rng_seed=5, tilt_sigma_deg=0.0, kappa_sigma_deg=0.0, terrain_relief_m=0.0, pixel_mm=0.012
    )
    assert b.gsd_m == pytest.approx(0.012 * 1500.0 / 152.0, rel=1e-12)
    R = rotation_matrix(*b.true_angles[0])
    ground = image_to_object(
        image_mm=np.array([[0.0, 0.0], [0.012, 0.0], [115.0, 0.0], [-115.0, 0.0]]),
        Z=300.0,
        position=b.true_position[0],
        rotation=R,
        focal_mm=152.0,
    )
    assert np.linalg.norm(ground[1] - ground[0]) == pytest.approx(b.gsd_m, rel=1e-9)
    assert np.linalg.norm(ground[2] - ground[3]) == pytest.approx(b.footprint_m[0], rel=1e-9)


def _footprints(b) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Ground extent (x_min, x_max, y_min, y_max) of each image's full format at mean Z."""
    corners = np.array([[-115.0, -115.0], [115.0, -115.0], [115.0, 115.0], [-115.0, 115.0]])
    R = rotation_matrix(b.true_angles[:, 0], b.true_angles[:, 1], b.true_angles[:, 2])
    g = image_to_object(
        image_mm=corners[None, :, :],
        Z=300.0,
        position=b.true_position[:, None, :],
        rotation=R[:, None, :, :],
        focal_mm=152.0,
    )
    return np.column_stack([g[..., 0].min(1), g[..., 0].max(1), g[..., 1].min(1), g[..., 1].max(1)])


@pytest.mark.parametrize(
    ("p", "q", "tilt", "tol", "tol_mean"),
    [(0.6, 0.3, 0.0, 1e-9, 1e-9), (0.6, 0.3, 1.5, 0.1, 0.03), (0.8, 0.2, 1.0, 0.07, 0.02)],
)
def test_overlaps_are_what_was_asked(
    p: float, q: float, tilt: float, tol: float, tol_mean: float
) -> None:
    """Footprint overlaps; a tilt of ``t`` shifts a footprint by ``H tan t`` (1.7 % at 1.5 deg),
    so single overlaps get 4 sigma of the difference of two images, their mean less."""
    b = simulate_block(
        rng_seed=6, strips=3, images_per_strip=5, forward_overlap=p, side_overlap=q,
        tilt_sigma_deg=tilt, kappa_sigma_deg=tilt, tie_points_per_image=40, control="none",
    )  # fmt: skip
    fp = _footprints(b)
    length = fp[:, 1] - fp[:, 0]
    width = fp[:, 3] - fp[:, 2]
    fwd, side = [], []
    for s in range(3):
        idx = np.flatnonzero(b.strip == s)
        idx = idx[np.argsort(b.true_position[idx, 0])]
        a, c = fp[idx[:-1]], fp[idx[1:]]
        fwd.extend((a[:, 1] - c[:, 0]) / length[idx[:-1]])
    for s in range(2):
        a = fp[b.strip == s].mean(0)
        c = fp[b.strip == s + 1].mean(0)
        side.append((a[3] - c[2]) / width.mean())
    assert_allclose(fwd, p, atol=tol)
    assert_allclose(side, q, atol=tol)
    assert np.mean(fwd) == pytest.approx(p, abs=tol_mean)
    assert np.mean(side) == pytest.approx(q, abs=tol_mean)
    # headings alternate: kappa ~ 0 on even strips, ~ 180 deg on odd ones
    kappa = np.rad2deg(b.true_angles[:, 2])
    assert np.all(np.abs(np.where(b.strip % 2 == 1, kappa - 180.0, kappa)) < 5 * max(tilt, 0.1))


def test_tracks_without_limit_are_every_image_that_sees_the_point() -> None:
    b = simulate_block(rng_seed=7, strips=3, images_per_strip=6, image_noise=False)
    p = b.problem
    k = p.n_images
    # count the images that see each point by brute force over all images
    R = rotation_matrix(b.true_angles[:, 0], b.true_angles[:, 1], b.true_angles[:, 2])
    seen = np.zeros((p.n_points, k), dtype=bool)
    for i in range(k):
        xy = _cv2_project(b.true_points, b.true_position[i], b.true_angles[i], 152.0, (0, 0))
        depth = (R[i].T @ (b.true_points - b.true_position[i]).T)[2]
        seen[:, i] = (np.abs(xy) < USABLE * 230.0).all(1) & (depth < 0)
    tie = p.point_role == PointRole.TIE
    assert_array_equal(b.track_length[tie], seen[tie].sum(1))
    # 60/30 %: tracks of 2 to 6 images, mostly
    counts = np.bincount(b.track_length[tie])
    assert counts[2:7].sum() / tie.sum() > 0.95
    assert 2.5 < b.track_length[tie].mean() < 4.5
    per_image = np.bincount(p.obs_image[tie[p.obs_point]], minlength=k)
    assert per_image.mean() == pytest.approx(150, abs=1)


def test_track_length_control_and_points_per_image() -> None:
    b = simulate_block(
        rng_seed=8, strips=3, images_per_strip=6, track_length=(3, 4), control="none"
    )
    L = b.track_length
    assert set(np.unique(L)) == {3, 4}
    assert L.mean() == pytest.approx(3.5, abs=1e-3)
    assert b.problem.n_observations / b.problem.n_images == pytest.approx(150, abs=1)
    b2 = simulate_block(rng_seed=8, strips=3, images_per_strip=6, track_length=2, control="none")
    assert np.all(b2.track_length == 2)


def test_terrain_relief_and_points_on_it() -> None:
    b = simulate_block(rng_seed=9, terrain_relief_m=120.0, terrain_mean_m=250.0, check_points=3)
    _, _, Z = b.terrain.grid(401)
    assert Z.max() - Z.min() == pytest.approx(120.0, rel=0.01)
    assert Z.mean() == pytest.approx(250.0, abs=1.0)
    T = b.true_points
    assert_allclose(T[:, 2], b.terrain.height(x=T[:, 0], y=T[:, 1]), atol=1e-9)
    flat = simulate_block(rng_seed=9, terrain_relief_m=0.0)
    assert_allclose(flat.true_points[:, 2], 300.0, atol=1e-9)


def test_seeded_reproducible_and_streams_independent() -> None:
    kw = dict(rng_seed=11, check_points=3, gnss_sigma_m=0.05, imu_sigma_deg=0.005)
    a, b = simulate_block(**kw), simulate_block(**kw)  # type: ignore[arg-type]
    for name in ("obs_mm", "points", "position", "angles", "control_xyz", "gnss_xyz", "imu_angles"):
        assert_array_equal(getattr(a.problem, name), getattr(b.problem, name))
    assert_array_equal(a.true_points, b.true_points)
    c = simulate_block(**{**kw, "rng_seed": 12})  # type: ignore[arg-type]
    assert not np.array_equal(a.true_angles, c.true_angles)
    # blunders switched on: same geometry, noise and start values; only the blunders differ
    d = simulate_block(**kw, image_blunders=2, control_blunders=1)  # type: ignore[arg-type]
    assert_array_equal(d.problem.points, a.problem.points)
    assert_array_equal(d.problem.position, a.problem.position)
    diff = d.problem.obs_mm - a.problem.obs_mm
    assert_array_equal(np.flatnonzero(np.abs(diff).sum(1)), d.blunder_obs)
    assert_allclose(diff[d.blunder_obs], d.blunder_mm, atol=1e-15)
    assert_allclose(np.abs(d.blunder_mm).sum(1), 20 * 0.003)
    assert np.all(d.track_length[d.problem.obs_point[d.blunder_obs]] >= 3)
    dc = d.problem.control_xyz - a.problem.control_xyz
    assert_array_equal(np.flatnonzero(np.abs(dc).sum(1)), d.control_blunder_point)
    assert_allclose(np.linalg.norm(dc[d.control_blunder_point], axis=1), 1.0)


def test_control_layout_components_and_sigmas() -> None:
    b = simulate_block(
        rng_seed=13, strips=3, images_per_strip=9, control="corners+edges",
        control_components=("xyz", "xy", "z"), control_sigma_m=(0.02, 0.02, 0.03),
        control_noise=False, check_points=5,
    )  # fmt: skip
    p = b.problem
    ctl = b.control_points
    assert ctl.size == 4 + 2 * 1 + 2 * 2  # corners, long edges every 4 bases (8 bases), short
    given = np.isfinite(p.control_sigma_m[ctl])
    expect = np.array([[1, 1, 1], [1, 1, 0], [0, 0, 1]], bool)[np.arange(ctl.size) % 3]
    assert_array_equal(given, expect)
    assert_allclose(
        p.control_sigma_m[ctl][given], np.broadcast_to([0.02, 0.02, 0.03], given.shape)[given]
    )
    assert_allclose(p.control_xyz[ctl][given], b.true_points[ctl][given], atol=0)  # no noise
    assert np.all(p.control_xyz[ctl][~given] == 0)  # the truth is not leaked
    chk = b.check_points
    assert chk.size == 5
    assert np.all(np.isinf(p.control_sigma_m[chk]))
    assert_allclose(p.control_xyz[chk], b.true_points[chk])
    assert np.all(b.track_length[ctl] >= 2)
    assert np.all(b.track_length[chk] >= 2)
    assert p.has_control
    # corners: near the block corners, in the outer strips
    corners = b.true_points[ctl[:4], :2]
    assert_allclose(corners[:, 0], [0, 8 * b.base_m, 0, 8 * b.base_m], atol=1e-6)
    # random control with noise: errors of the stated size
    r = simulate_block(rng_seed=14, strips=4, images_per_strip=8, control=200, control_sigma_m=0.05)
    err = r.problem.control_xyz[r.control_points] - r.true_points[r.control_points]
    assert abs(err.std() / 0.05 - 1) < 0.15


def test_gnss_imu_and_start_values() -> None:
    b = simulate_block(
        rng_seed=15, strips=6, images_per_strip=10, gnss_sigma_m=(0.05, 0.05, 0.1),
        imu_sigma_deg=0.01, tie_points_per_image=60, initial_position_sigma_m=3.0,
        initial_angle_sigma_deg=0.3, initial_point_sigma_m=1.5, control="none",
    )  # fmt: skip
    p = b.problem
    assert_array_equal(p.gnss_image, np.arange(60))
    g = (p.gnss_xyz - b.true_position) / np.array([0.05, 0.05, 0.1])
    assert abs(g.std() - 1) < 0.2
    a = (p.imu_angles - b.true_angles) / np.deg2rad(0.01)
    assert abs(a.std() - 1) < 0.2
    assert abs((p.position - b.true_position).std() / 3.0 - 1) < 0.15
    assert abs(np.rad2deg(p.angles - b.true_angles).std() / 0.3 - 1) < 0.15
    assert abs((p.points - b.true_points).std() / 1.5 - 1) < 0.05
    # start points by intersection: consistent with the perturbed orientations, metres off
    c = simulate_block(rng_seed=15, initial_points="intersect", control="none")
    e = np.linalg.norm(c.problem.points - c.true_points, axis=1)
    assert np.all(np.isfinite(e))
    assert 0.1 < np.median(e) < 30.0


def test_large_block_is_fast_and_as_asked() -> None:
    t0 = time.perf_counter()
    b = large_block(n_images=1000, rng_seed=1)
    elapsed = time.perf_counter() - t0
    p = b.problem
    assert p.n_images == 1000
    assert elapsed < 8.0, f"large_block(1000) took {elapsed:.1f} s"
    assert p.n_observations / 1000 == pytest.approx(150, abs=0.5)
    assert b.track_length.mean() == pytest.approx(3.5, abs=1e-3)
    assert not p.has_control
    assert np.all(np.bincount(p.obs_image, minlength=1000) >= 20)
    small = large_block(n_images=50, rng_seed=1)
    assert small.problem.n_images == 50
    assert small.strip.max() == 4


@pytest.mark.parametrize(
    "kwargs",
    [
        {"track_length": (1, 3)},
        {"forward_overlap": 1.0},
        {"strips": 0},
        {"control": "ring"},
        {"control_components": "xz"},
        {"n_images": 1},
        {"initial_points": "guess"},
        {"terrain_relief_m": 2000.0},
        {"image_blunders": 10**6},
    ],
)
def test_bad_options_are_named(kwargs: dict) -> None:  # type: ignore[type-arg]
    name = next(iter(kwargs))
    with pytest.raises(ShapeMismatch, match=name):
        simulate_block(rng_seed=1, **kwargs)
