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
