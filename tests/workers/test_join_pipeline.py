"""A strip end that shares no pair with the block, joined through its own control (slow:
pycolmap).

The block: 2 strips of 6 digital images (800 px), strip 0's first 3 images moved away by a
gap in the flight that leaves 2 % forward overlap with the rest (too little to match) and the
second strip leaving those positions out; 4 control points seen only by the end's images
(``strip_end_control``) besides 8 at random (6 of all in the end, 6 in the rest; 4 check
points in each). COLMAP builds two models; the sfm stage keeps the
small one in its own frame, the absolute stage places it by its control, and one adjustment
orients all 8 images. One SfM run; the variant with too little control changes only
observations.csv and re-runs absolute, adjust and report.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.options import JobOptions, MatchingJobOptions
from tests.workers.test_pipeline import _accuracy, _rows, _write_rows
from workers.block import read_block
from workers.pipeline import run_pipeline
from workers.synth import write_block

pytestmark = pytest.mark.slow

OPTIONS = JobOptions(matching=MatchingJobOptions(max_features=3000))
BLOCK = dict(
    seed=3,
    strips=2,
    images_per_strip=6,
    camera="digital",
    scan_px=800,
    control=8,
    check_points=8,
    strip_end_images=3,
    strip_end_overlap=0.02,
    strip_end_control=4,
)
END = ("S00_000.jpg", "S00_001.jpg", "S00_002.jpg")


@pytest.fixture(scope="module")
def joined(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    block = tmp_path_factory.mktemp("join") / "block"
    write_block(block, **BLOCK)  # type: ignore[arg-type]
    work = tmp_path_factory.mktemp("join_run")
    run_pipeline(read_block(block), work, OPTIONS)
    return block, work


def _in_end(block: Path, role: str) -> list[str]:
    """The control or check points measured in the strip end's images only."""
    roles = {r["name"]: r.get("role", "control") for r in _rows(block / "points.csv")}
    images: dict[str, set[str]] = {}
    for r in _rows(block / "observations.csv"):
        images.setdefault(r["point"], set()).add(r["image"])
    return sorted(p for p, imgs in images.items() if roles.get(p) == role and imgs <= set(END))


def _end_check_rmse(block: Path, work: Path, gsd: float) -> tuple[float, float, int]:
    """RMSE of the strip end's check points (GSD): max of X, Y; Z; how many."""
    names = set(_in_end(block, "check"))
    points = json.loads((work / "stages" / "adjust.json").read_text())["points"]
    res = np.array(
        [[p["residual"][c] for c in ("dX", "dY", "dZ")] for p in points if p["name"] in names]
    ).reshape(-1, 3)
    rmse = np.sqrt(np.mean(res**2, axis=0)) / gsd
    return float(max(rmse[0], rmse[1])), float(rmse[2]), len(res)


def test_strip_end_without_a_pair_is_joined_through_its_control(
    joined: tuple[Path, Path],
) -> None:
    block, work = joined
    sfm = json.loads((work / "stages" / "sfm.json").read_text())
    # COLMAP's own result: the end is a separate model (plain COLMAP orients 5 of 8 with it
    # left out).
    assert [sorted(p["images"]) for p in sfm["parts"]] == [list(END)], sfm["parts"]
    assert len(sfm["images"]) == 5
    rep = json.loads((work / "results" / "report.json").read_text())
    warnings = rep["warnings"]
    named = [w for w in warnings if "joined to the block through control points" in w]
    print("joined:", named)
    assert len(named) == 1, warnings
    assert all(n in named[0] for n in END), named
    assert not [w for w in warnings if "was left out" in w], warnings
    acc = _accuracy(block, work)
    print("accuracy:", acc)
    assert acc["oriented"] == acc["images"] == 8, acc
    assert acc["check_count"] >= 6, acc
    # Plan as test_pipeline._assert_accurate (1 GSD); heights looser than its 1.5 GSD: the
    # check points here have 2 rays at H/B 2.4 with 0.3 px measurement noise, sigma_Z about
    # H/B * sqrt(2) * 0.3 px = 1.0 GSD from the measurements alone, and the strip end's 3
    # images are held by their control only (the same block joined by tie points, strip end
    # overlap 0.45: 0.36 GSD in plan, 1.0 in Z; here 0.35 and 1.8).
    assert acc["check_xy"] <= 1.0, acc
    assert acc["check_z"] <= 2.5, acc
    assert acc["centre"] <= 1.5, acc
    assert acc["eo_error_over_sigma"] < 2.0, acc  # the reported sigmas fit the errors
    # The end's own check points (placed by its control alone): 0.34 GSD in plan, 2.35 in Z.
    gsd = float(json.loads((block / "truth" / "block.json").read_text())["gsd_m"])
    xy, z, n = _end_check_rmse(block, work, gsd)
    print(f"strip end check points: {n}, RMSE {xy:.2f} GSD in plan, {z:.2f} GSD in Z")
    assert n >= 3
    assert xy <= 1.0
    assert z <= 3.0


def test_strip_end_with_too_little_control_is_named_and_left_out(
    joined: tuple[Path, Path], tmp_path: Path
) -> None:
    base_block, base_work = joined
    block, work = tmp_path / "block", tmp_path / "work"
    shutil.copytree(base_block, block)
    shutil.copytree(base_work, work)
    for stage in ("absolute", "adjust", "report"):
        for f in (work / "stages").glob(f"{stage}.*"):
            f.unlink()
    own = _in_end(block, "control")
    assert len(own) >= 4, own
    drop = set(own[2:])  # 2 control points left in the end
    rows = [r for r in _rows(block / "observations.csv") if r["point"] not in drop]
    _write_rows(block / "observations.csv", rows)
    result = run_pipeline(read_block(block), work, OPTIONS)
    warnings = result.report["warnings"]
    named = [w for w in warnings if "was left out" in w]
    print("left out:", named)
    assert len(named) == 1, warnings
    assert "2 control point(s) measured in at least 2 of its images" in named[0]
    assert "3 needed to place it" in named[0]
    assert all(n in named[0] for n in END)
    acc = _accuracy(block, work)
    print("accuracy:", acc)
    assert acc["oriented"] == 5, acc
    assert acc["images"] == 8, acc
    assert acc["check_xy"] <= 1.0, acc
    assert acc["check_z"] <= 2.0, acc  # the rest's own: 1.1 GSD in the joined run
