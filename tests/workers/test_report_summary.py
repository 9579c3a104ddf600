"""The report's RMSE per role skips a component that was not given (workers.stages.report), and
the points CSV leaves it empty (service.formats.exports)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.formats.exports import result_points_csv
from workers.outputs import AdjustOutput
from workers.stages.report import summary, write_tie_points
from workers.store import StageStore


def test_rmse_skips_components_not_given() -> None:
    pts = [
        {"name": "P1", "role": "control", "used_as_control": True,
         "given": {"X": 1.0, "Y": 2.0, "Z": None}, "adjusted": {"X": 1.5, "Y": 1.0, "Z": 3.0},
         "residual": {"dX": 0.5, "dY": -1.0, "dZ": None}, "images": 3},
        {"name": "H1", "role": "control", "used_as_control": True,
         "given": {"X": 5.0, "Y": 6.0, "Z": 300.0}, "adjusted": {"X": 6.0, "Y": 6.0, "Z": 300.02},
         "residual": {"dX": None, "dY": None, "dZ": 0.02}, "images": 2},
    ]  # fmt: skip
    s = summary(pts)["control"]
    assert (s["rmse_X"], s["rmse_Y"], s["rmse_Z"], s["count"]) == (0.5, 1.0, 0.02, 2)
    assert summary(pts)["check"]["rmse_X"] is None
    lines = result_points_csv(pts).splitlines()
    assert lines[1].split(",")[5] == ""  # the Z not given is an empty cell


def test_two_points_at_the_same_spot_of_an_image_are_named() -> None:
    from types import SimpleNamespace

    from service.formats.tables import ImageObservation
    from workers.stages.absolute import _same_spot

    ctx = SimpleNamespace(warnings=[])
    obs = {
        "A": [ImageObservation("i1.tif", "A", 100.0, 200.0), ImageObservation("i2.tif", "A", 5, 5)],
        "B": [
            ImageObservation("i1.tif", "B", 101.0, 201.5),
            ImageObservation("i2.tif", "B", 90, 9),
        ],
    }
    _same_spot(ctx, obs)  # type: ignore[arg-type]
    assert len(ctx.warnings) == 1
    assert "'A' and 'B'" in ctx.warnings[0]
    assert "'i1.tif'" in ctx.warnings[0]
    # The same point measured twice at one spot is not named as two points.
    ctx = SimpleNamespace(warnings=[])
    twice = {"A": [ImageObservation("i1.tif", "A", 100.0, 200.0)] * 2}
    _same_spot(ctx, twice)  # type: ignore[arg-type]
    assert ctx.warnings == []


def test_tie_points_file_keeps_the_points_of_two_or_more_images(tmp_path: Path) -> None:
    """results/tie_points.npz (written by the report stage for the worker and aerotri process
    alike): the points seen in 2+ images, renumbered, with their observations."""
    store = StageStore(tmp_path)
    adjusted = AdjustOutput(
        exterior=[{"image": "a.tif"}, {"image": "b.tif"}, {"image": "c.tif"}],
        points=[],
        sigma0=1.0,
        redundancy=10,
        observations=20,
        unknowns=10,
        iterations=3,
        datum="control",
        rms_image_residual_um=1.0,
        rms_image_residual_px=0.1,
        tie_points=2,
        multiplicity_histogram={"2": 1, "3": 1},
        rejected_observations=[],
        image_sigma_um=2.0,
        tie_point_xyz=np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]),
        tie_obs_point=np.array([0, 0, 1, 2, 2, 2]),
        tie_obs_image=np.array([0, 1, 0, 0, 1, 2]),
    )
    store.save("adjust", *adjusted.to_json())
    path = tmp_path / "results" / "tie_points.npz"
    assert write_tie_points(store, path) == 2
    with np.load(path) as npz:
        assert npz["xyz"].tolist() == [[0.0, 0.0, 0.0], [2.0, 2.0, 2.0]]
        assert npz["images"].tolist() == [2, 3]
        assert npz["obs_point"].tolist() == [0, 0, 1, 1, 1]
        assert npz["obs_image"].tolist() == [0, 1, 0, 1, 2]
        assert npz["image_names"].tolist() == ["a.tif", "b.tif", "c.tif"]
