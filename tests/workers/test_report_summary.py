"""The report's RMSE per role skips a component that was not given (workers.stages.report)."""

from __future__ import annotations

from workers.stages.report import points_csv, summary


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
    lines = points_csv(pts).splitlines()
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
