"""The adjust stage's variance component of the tie points (workers.stages.adjust).

Reference: a simulated block (service.photogrammetry.simulate) whose image noise is known;
adjusted with an a priori sigma three times too large, the tie group's variance factor must
come out as the true ratio 1/3, and as 1 with the right sigma.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.photogrammetry.bundle.problem import PointRole
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.calibration import CameraCalibration
from service.photogrammetry.simulate import simulate_block
from workers.stages.adjust import calibration_setup, calibration_table, variance_factor


@pytest.mark.parametrize("trim", [None, 4.0])
@pytest.mark.parametrize("apriori", [1.0, 3.0])
def test_tie_variance_factor_recovers_the_true_noise(trim: float | None, apriori: float) -> None:
    block = simulate_block(rng_seed=2, image_sigma_mm=0.003, tie_points_per_image=200)
    prob = dataclasses.replace(block.problem, obs_sigma_mm=block.problem.obs_sigma_mm * apriori)
    res = adjust(prob, AdjustmentOptions(blunder_detection=True, max_rejections=0))
    tie = res.used & (np.asarray(prob.point_role)[prob.obs_point] == PointRole.TIE)
    f = variance_factor(
        res.residuals_mm[tie],
        prob.obs_sigma_mm[tie, 0],
        res.redundancy_numbers[tie],
        trim=trim,
    )
    assert f is not None
    # ~2000 tie observations: the estimate's relative standard error is ~2 % (MAD: ~3 %).
    assert f == pytest.approx(1.0 / apriori, rel=0.08)


def test_trimmed_factor_ignores_blunders() -> None:
    """20 blunders of 20 sigma among the tie measurements: the plain factor is inflated (by
    about sqrt(1 + 20 * 400 / 4000) = 1.7, more with their leak into the other rays of their
    points), the trimmed one (at the data snooping's critical value) stays within 20 % of the
    true 1: the leak remains, and the stage's later passes, after data snooping, remove it."""
    block = simulate_block(
        rng_seed=3, image_sigma_mm=0.003, tie_points_per_image=200, image_blunders=20
    )
    prob = block.problem
    res = adjust(prob, AdjustmentOptions(blunder_detection=True, max_rejections=0))
    tie = res.used & (np.asarray(prob.point_role)[prob.obs_point] == PointRole.TIE)
    args = (res.residuals_mm[tie], prob.obs_sigma_mm[tie, 0], res.redundancy_numbers[tie])
    plain = variance_factor(*args)
    trimmed = variance_factor(*args, trim=4.5)
    assert plain is not None
    assert plain > 1.5  # 2.16
    assert trimmed is not None
    assert 0.95 < trimmed < 1.2  # 1.14


def test_variance_factor_needs_redundancy() -> None:
    v = np.ones((4, 2))  # 8 components: fewer than 10
    assert variance_factor(v, np.ones(4), np.full((4, 2), 0.5)) is None
    assert variance_factor(v, np.ones(4), np.zeros((4, 2)), trim=4.0) is None


def _camera(**extra: object) -> CameraCalibration:
    data = {
        "name": "exif",
        "kind": "digital",
        "focal_mm": 30.0,
        "principal_point_mm": [0.0, 0.0],
        "pixel_size_um": 6.0,
        "sensor_px": [4000, 3000],
        **extra,
    }
    return CameraCalibration.from_dict(data)


def test_calibration_setup_of_approximate_and_calibrated_cameras() -> None:
    """An approximate camera starts from the SfM's refined camera (hand-made
    ``refined_cameras``) with all four groups and priors on the EXIF values; a calibrated
    camera keeps its protocol and only the user's groups, its other parameters held."""
    exif = _camera(approximate=["focal_mm", "principal_point_mm", "radial_distortion"])
    proto = dataclasses.replace(_camera(), name="rc30", focal_mm=153.2)
    refined = {"exif": {**exif.to_dict(), "focal_mm": 30.4, "principal_point_mm": [0.02, -0.01]}}
    cams = {"exif": exif, "rc30": proto}
    s = calibration_setup(cams, ["exif", "rc30"], refined, ("focal",))
    assert s.groups == ("focal", "principal_point", "radial", "decentring")
    assert s.focal_mm.tolist() == [30.4, 153.2]  # refined start, protocol
    assert s.principal_point_mm[0].tolist() == [0.02, -0.01]
    assert s.prior[0, :3].tolist() == [30.0, 0.0, 0.0]  # centred on EXIF
    assert s.prior_sigma[0, 0] == pytest.approx(0.9)  # 3 % of 30 mm
    assert s.prior_sigma[0, 1] == pytest.approx(0.015 * 24.0)
    assert np.all(np.isfinite(s.prior_sigma[0]))
    assert s.prior_sigma[1, 0] == np.inf  # the user's group: free
    assert np.all(s.prior_sigma[1, 1:] == 0)  # the rest held for the calibrated camera
    # Without the SfM's refined camera: the camera itself.
    s2 = calibration_setup(cams, ["exif"], None, ())
    assert s2.focal_mm.tolist() == [30.0]
    assert s2.refined == {}
    # Calibrated only, no groups: nothing estimated, as before.
    s3 = calibration_setup(cams, ["rc30"], refined, ())
    assert s3.groups == ()


def test_calibration_table_names_held_parameters() -> None:
    """The table from an adjustment whose flat block holds f (a 2 x 4 film block over 2 m of
    relief, f free: held as not determined)."""
    block = simulate_block(rng_seed=5, strips=2, images_per_strip=4, terrain_relief_m=2.0)
    cams = {"c": dataclasses.replace(_camera(), name="c", focal_mm=152.0)}
    setup = calibration_setup(cams, ["c"], None, ("focal", "radial"))
    prob = dataclasses.replace(
        block.problem,
        calibration_prior=setup.prior,
        calibration_prior_sigma=setup.prior_sigma,
        camera_names=("c",),
    )
    res = adjust(prob, AdjustmentOptions(blunder_detection=False, self_calibration=setup.groups))
    table = calibration_table(res, setup, ["c"])
    rows = {r["parameter"]: r for r in table[0]["parameters"]}
    assert rows["f"]["status"] == "held (not determined)", res.warnings
    assert rows["K1"]["status"] == "estimated"
    assert rows["K1"]["sigma"] > 0
    assert rows["x0"]["status"] == "not estimated"
    assert rows["P1"]["status"] == "not estimated"
    assert any(
        c["parameter"] == "f" and c["element"] == "Z0" for c in table[0]["exterior_correlations"]
    )
