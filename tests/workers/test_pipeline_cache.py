"""A re-run after a control edit reuses the first run's interior orientation, features,
matches and SfM model from the stage cache; progress moves within extraction and matching
(slow: pycolmap on a small synthetic film block)."""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.options import AdjustmentJobOptions, JobOptions, MatchingJobOptions
from workers.block import read_block
from workers.cache import CACHED_STAGES, StageCache
from workers.pipeline import PipelineStatus, run_pipeline
from workers.synth import write_block

pytestmark = pytest.mark.slow

OPTIONS = JobOptions(matching=MatchingJobOptions(max_features=2000))


def _shift_control(block: Path, out: Path, dz: float) -> None:
    """A copy of the block with every control point's Z moved by ``dz`` and its sigma changed."""
    shutil.copytree(block, out)
    rows = list(csv.DictReader(io.StringIO((block / "points.csv").read_text())))
    for r in rows:
        if r["role"] == "control":
            r["Z"] = repr(float(r["Z"]) + dz)
            if "sigma_z_m" in r:
                r["sigma_z_m"] = "0.05"
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    (out / "points.csv").write_text(buf.getvalue())


def _within(events: list[PipelineStatus], stage: str) -> list[PipelineStatus]:
    return [e for e in events if e.stage == stage and e.detail and " of " in e.detail]


def test_a_control_edit_reruns_only_absolute_adjust_and_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("workers.colmap.watch._PROGRESS_INTERVAL_S", 0.05)
    block = tmp_path / "block"
    write_block(block, seed=5, strips=2, images_per_strip=3, camera="film", scan_px=1000)
    cache = StageCache(tmp_path / "cache", max_bytes=10**9)
    events: list[PipelineStatus] = []
    first = run_pipeline(
        read_block(block), tmp_path / "w1", OPTIONS, cache=cache, status=events.append
    )
    assert first.cached == ()
    assert {r.source for r in first.stages} == {"computed"}

    # Progress: monotone over the run, and moving within extraction and matching.
    fractions = [e.progress for e in events]
    assert fractions == sorted(fractions)
    extraction = _within(events, "features")
    assert [e.detail for e in extraction][-1] == "6 of 6 images extracted"
    assert len({e.progress for e in extraction}) >= 3, [e.detail for e in extraction]
    matching = _within(events, "matching")
    assert matching
    assert matching[-1].detail == "15 of 15 pairs matched"
    assert len({e.progress for e in matching}) >= 2, [e.detail for e in matching]
    assert any(e.eta_seconds is not None and e.eta_seconds > 0 for e in extraction + matching)

    # The control moved (and its sigma changed), the adjustment options too: a cache hit.
    edited = tmp_path / "edited"
    _shift_control(block, edited, dz=0.05)
    options = JobOptions(matching=OPTIONS.matching, adjustment=AdjustmentJobOptions(robust="huber"))
    second = run_pipeline(read_block(edited), tmp_path / "w2", options, cache=cache)
    assert second.cached == CACHED_STAGES
    assert [r.stage for r in second.stages if r.source == "computed"] == [
        "ingest", "absolute", "adjust", "report"
    ]  # fmt: skip
    with (
        np.load(tmp_path / "w1" / "stages" / "sfm.npz") as a,
        np.load(tmp_path / "w2" / "stages" / "sfm.npz") as b,
    ):
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    db = "colmap/database.db"
    assert (tmp_path / "w2" / db).read_bytes() == (tmp_path / "w1" / db).read_bytes()
    for stage in CACHED_STAGES:
        a, b = (
            json.loads((tmp_path / w / "stages" / f"{stage}.json").read_text())
            for w in ["w1", "w2"]
        )
        assert b["_cache"]["computed_seconds"] == a["_seconds"]
        assert {k: v for k, v in b.items() if k not in ("_seconds", "_cache")} == {
            k: v for k, v in a.items() if k != "_seconds"
        }
    # The adjustment ran on the edited control: the report's control differs from the first.
    assert second.report["summary"] != first.report["summary"]

    # The command line, with the same cache folder: the same reuse.
    from typer.testing import CliRunner

    from cli.main import app

    args = ["process", str(edited), "--out", str(tmp_path / "w4"), "--cache", str(cache.root)]
    args += ["--max-features", str(OPTIONS.matching.max_features)]
    cli = CliRunner().invoke(app, args)
    assert cli.exit_code == 0, cli.output
    assert "from the cache: interior, features, matching, sfm" in cli.output

    # A changed scan misses from interior on.
    changed = tmp_path / "changed"
    shutil.copytree(block, changed)
    img = sorted((changed / "images").iterdir())[0]
    pixels = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
    pixels[500, 500] ^= 1  # one grey value of one pixel
    assert cv2.imwrite(str(img), pixels)
    third = run_pipeline(
        read_block(changed), tmp_path / "w3", OPTIONS, cache=cache, stop_after="interior"
    )
    assert third.cached == ()
