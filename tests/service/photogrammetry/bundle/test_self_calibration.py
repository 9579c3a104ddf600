"""The self-calibration set-up of a block's cameras and its report table
(service.photogrammetry.bundle.self_calibration; moved from workers.stages.adjust), on
hand-made cameras and a seeded synthetic block."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from service.photogrammetry.bundle.self_calibration import calibration_setup, calibration_table
from service.photogrammetry.bundle.solver import AdjustmentOptions, adjust
from service.photogrammetry.calibration import CameraCalibration
from service.synthetic.simulate import simulate_block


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
