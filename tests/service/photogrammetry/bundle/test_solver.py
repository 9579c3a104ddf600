"""Bundle block adjustment on seeded synthetic blocks with known truth."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.bundle.solver import AdjustmentOptions, BundleResult, adjust
from service.photogrammetry.errors import ShapeMismatch
from service.synthetic.simulate import SyntheticBlock, simulate_block
from tests.service.photogrammetry.bundle.blocks import with_changes

NO_SNOOP = AdjustmentOptions(blunder_detection=False)


def _eo_z(result: BundleResult, block: SyntheticBlock) -> np.ndarray:
    assert result.covariance_exterior is not None
    sd = np.sqrt(np.diagonal(result.covariance_exterior, axis1=1, axis2=2))
    d_ang = np.angle(np.exp(1j * (result.angles - block.true_angles)))
    return np.column_stack([result.position - block.true_position, d_ang]) / sd


def test_monte_carlo_statistics_are_honest() -> None:
    """50 seeded 2 x 4 film blocks (3 um noise, 10 control, 10 check points).

    sigma0 within 0.9-1.1; >= 99 % of the exterior orientation elements within 3 reported
    sigmas of the truth; check point RMSE / predicted precision within 0.8-1.25 per axis.
    """
    sigma0, z, err2, var = [], [], [], []
    for seed in range(50):
        block = simulate_block(rng_seed=seed, strips=2, images_per_strip=4, check_points=10)
        p = block.problem
        r = adjust(p, NO_SNOOP)
        assert r.converged
        assert r.datum == "control"
        sigma0.append(r.sigma0)
        z.append(_eo_z(r, block))
        chk = p.point_role == PointRole.CHECK
        assert r.check_intersected[chk].all()
        assert r.covariance_points is not None
        err2.append((r.points[chk] - block.true_points[chk]) ** 2)
        var.append(np.diagonal(r.covariance_points[chk], axis1=1, axis2=2))
    s0 = np.array(sigma0)
    assert np.all((s0 > 0.9) & (s0 < 1.1)), s0
    zz = np.concatenate(z)
    assert np.mean(np.abs(zz) < 3) >= 0.99
    assert 0.85 < zz.std() < 1.15
    ratio = np.sqrt(np.concatenate(err2).mean(axis=0) / np.concatenate(var).mean(axis=0))
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_residuals_in_pixels() -> None:
    block = simulate_block(rng_seed=12, strips=1, images_per_strip=3, control=6)
    p = with_changes(block.problem, obs_mm_per_px=np.full(block.problem.n_observations, 0.012))
    r = adjust(p, NO_SNOOP)
    assert_allclose(r.residuals_px, r.residuals_mm / 0.012)
    assert adjust(block.problem, NO_SNOOP).residuals_px.tolist() == r.residuals_mm.tolist()


def test_robust_loss_resists_blunders_without_snooping() -> None:
    clean = adjust(simulate_block(rng_seed=13, strips=2, images_per_strip=4).problem, NO_SNOOP)
    dirty = simulate_block(rng_seed=13, strips=2, images_per_strip=4, image_blunders=5)
    plain = adjust(dirty.problem, NO_SNOOP)
    assert clean.covariance_exterior is not None
    sd = np.sqrt(np.diagonal(clean.covariance_exterior, axis1=1, axis2=2))[:, :3]
    for loss in ("huber", "cauchy"):
        r = adjust(
            dirty.problem,
            AdjustmentOptions(blunder_detection=False, robust=loss, robust_threshold=3.0),
        )
        err = np.abs(r.position - clean.position) / sd
        err_plain = np.abs(plain.position - clean.position) / sd
        assert err.max() < 0.5 * err_plain.max(), (loss, err.max(), err_plain.max())
        assert err.max() < 1.0


def test_robust_loss_is_not_stopped_as_crawling() -> None:
    """IRLS converges linearly by design (Holland & Welsch 1977): with many blunders Huber's
    reweighting takes about 60 steps here (stopped as crawling after 11 before), which the
    early stop must not read as a crawl."""
    dirty = simulate_block(rng_seed=15, strips=2, images_per_strip=4, image_blunders=20)
    r = adjust(
        dirty.problem,
        AdjustmentOptions(blunder_detection=False, robust="huber", compute_covariance=False),
    )
    assert r.converged
    assert r.iterations > 20


def test_accuracy_on_a_film_block() -> None:
    """PITFALLS.md: a correct adjustment of a 2 x 4 film block reaches check points near
    0.35 GSD and projection centres near 0.5 GSD (here with 3 um = 0.25 px noise)."""
    block = simulate_block(rng_seed=11, strips=2, images_per_strip=4, check_points=20)
    r = adjust(block.problem)
    chk = block.problem.point_role == PointRole.CHECK
    rmse = np.sqrt(np.mean(r.control_residuals_m[chk] ** 2, axis=0)) / block.gsd_m
    centre = np.median(np.linalg.norm(r.position - block.true_position, axis=1)) / block.gsd_m
    assert np.all(rmse[:2] < 0.6), rmse
    assert rmse[2] < 1.0, rmse
    assert centre < 1.0, centre


def test_image_blunder_is_found_named_and_removed() -> None:
    clean = simulate_block(rng_seed=5, strips=2, images_per_strip=4, check_points=5)
    dirty = simulate_block(
        rng_seed=5,
        strips=2,
        images_per_strip=4,
        check_points=5,
        image_blunders=1,
        image_blunder_sigmas=20.0,
    )
    assert dirty.blunder_obs.size == 1
    r = adjust(dirty.problem)
    rejected = [x.observation for x in r.rejections if x.kind == "image"]
    assert rejected == [int(dirty.blunder_obs[0])]
    rej = r.rejections[0]
    assert rej.normalized_residual > 10
    assert rej.image == dirty.problem.image_names[dirty.problem.obs_image[rejected[0]]]
    ref = adjust(clean.problem)
    assert ref.rejections == ()
    assert r.covariance_exterior is not None
    sd = np.sqrt(np.diagonal(r.covariance_exterior, axis1=1, axis2=2))
    diff = np.column_stack([r.position - ref.position, r.angles - ref.angles])
    assert np.all(np.abs(diff) < sd)  # equal to the blunder-free solution within precision


def test_control_blunder_is_found_named_and_removed() -> None:
    block = simulate_block(
        rng_seed=7,
        strips=2,
        images_per_strip=4,
        check_points=5,
        control_blunders=1,
        control_blunder_m=1.0,
    )
    bad = int(block.control_blunder_point[0])
    r = adjust(block.problem)
    ctrl = [x for x in r.rejections if x.kind == "control"]
    assert [x.point for x in ctrl] == [block.problem.point_names[bad]]
    assert any(block.problem.point_names[bad] in w for w in r.warnings)
    clean = adjust(
        simulate_block(rng_seed=7, strips=2, images_per_strip=4, check_points=5).problem,
        NO_SNOOP,
    )
    assert r.covariance_exterior is not None
    sd = np.sqrt(np.diagonal(r.covariance_exterior, axis1=1, axis2=2))
    assert np.all(np.abs(r.position - clean.position) < 3 * sd[:, :3])


def test_imu_attitudes_enter_with_their_weight() -> None:
    kw = dict(rng_seed=14, strips=2, images_per_strip=4, control="none", gnss_sigma_m=0.05)
    without = adjust(simulate_block(**kw).problem, NO_SNOOP)  # type: ignore[arg-type]
    block = simulate_block(**kw, imu_sigma_deg=0.002)  # type: ignore[arg-type]
    r = adjust(block.problem, NO_SNOOP)
    assert 0.85 < r.sigma0 < 1.15
    assert r.n_equations == without.n_equations + 3 * block.problem.n_images
    assert r.covariance_exterior is not None
    assert without.covariance_exterior is not None
    sd_with = np.sqrt(np.diagonal(r.covariance_exterior, axis1=1, axis2=2))[:, 3:]
    sd_without = np.sqrt(np.diagonal(without.covariance_exterior, axis1=1, axis2=2))[:, 3:]
    assert np.all(sd_with < sd_without)  # attitude observations make the angles better
    z = np.angle(np.exp(1j * (r.angles - block.true_angles))) / sd_with
    assert np.mean(np.abs(z) < 3) > 0.95


def test_converges_from_a_poor_start() -> None:
    block = simulate_block(
        rng_seed=9,
        strips=3,
        images_per_strip=5,
        initial_position_sigma_m=20.0,
        initial_angle_sigma_deg=2.0,
        initial_point_sigma_m=20.0,
    )
    r = adjust(block.problem, NO_SNOOP)
    assert r.converged
    assert 0.9 < r.sigma0 < 1.1
    assert np.median(np.linalg.norm(r.position - block.true_position, axis=1)) < 0.2


def test_noise_free_block_recovers_the_truth() -> None:
    block = simulate_block(
        rng_seed=10,
        strips=2,
        images_per_strip=4,
        image_noise=False,
        control_noise=False,
        exterior_noise=False,
    )
    r = adjust(block.problem, NO_SNOOP)
    assert_allclose(r.position, block.true_position, atol=1e-6)
    assert_allclose(r.angles, block.true_angles, atol=1e-9)
    assert r.sigma0 < 1e-5


def test_self_calibration_recovers_focal_length_and_radial_distortion() -> None:
    """Observations made with f = 152.000 mm and 4 um of radial distortion at the edge; the
    protocol says 152.200 mm and no distortion. Self-calibration (focal, principal point,
    radial) recovers f and K1 within 3 reported sigmas (a 3 x 5 block over 300 m of relief,
    3 deg tilts: the relief separates f from the flying height, PITFALLS.md)."""
    block = simulate_block(
        rng_seed=21, strips=3, images_per_strip=5, terrain_relief_m=300, tilt_sigma_deg=3.0
    )
    p = block.problem
    r0 = float(np.hypot(*p.obs_mm.T).max())
    K1 = 0.004 / r0  # 4 um at the edge
    u = p.obs_mm / r0
    obs = p.obs_mm + r0 * u * (K1 * (u**2).sum(axis=1))[:, None]
    wrong = with_changes(p, obs_mm=obs, focal_mm=[152.2])
    plain = adjust(wrong, NO_SNOOP)
    assert plain.calibration is None
    groups = ("focal", "principal_point", "radial")
    r = adjust(wrong, AdjustmentOptions(blunder_detection=False, self_calibration=groups))
    assert r.converged
    assert 0.9 < r.sigma0 < 1.1
    assert r.calibration is not None
    assert r.covariance_calibration is not None
    assert r.calibration_radius_mm is not None
    assert r.calibration_radius_mm[0] == pytest.approx(r0, abs=0.01)  # of the given obs
    sd = np.sqrt(np.diag(r.covariance_calibration[0]))
    assert abs(r.calibration[0, 0] - 152.0) < 3 * sd[0]
    assert sd[0] < 0.1
    assert abs(r.calibration[0, 3] - K1) < 3 * sd[3]
    assert np.all(sd[6:] == 0)  # decentring not estimated
    assert r.n_unknowns == plain.n_unknowns + 6
    # The principal point was right: it stays within 3 sigma of zero.
    assert np.all(np.abs(r.calibration[0, 1:3]) < 3 * sd[1:3])
    with pytest.raises(ShapeMismatch, match="self_calibration"):
        adjust(wrong, AdjustmentOptions(self_calibration=("bogus",)))  # type: ignore[arg-type]
