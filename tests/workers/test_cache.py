"""The stage cache (workers/cache.py) and its use by the pipeline, on plain files and with
stand-in stages (fast; the pycolmap end to end is tests/workers/test_pipeline_cache.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import pytest

from service.formats.tables import ImageObservation, PointRecord
from service.options import AdjustmentJobOptions, InteriorJobOptions, JobOptions, MatchingJobOptions
from tests.lmk15 import CALIBRATION
from workers import stages as stage_module
from workers.block import ApproximateOrientation, BlockInputs
from workers.cache import (
    CACHED_STAGES,
    StageCache,
    changed_files,
    code_digest,
    snapshot,
    stage_keys,
)
from workers.context import StageContext
from workers.errors import StageFailed
from workers.pipeline import EtaEstimator, PipelineStatus, run_pipeline
from workers.stages import STAGES

VERSIONS = {"aerotri": "1.0", "pycolmap": "4.2.1", "colmap": "4.0", "code": "abc"}
IMAGES = ("a.tif", "b.tif", "c.tif")


def _inputs(root: Path, **changes: Any) -> BlockInputs:
    base: dict[str, Any] = {
        "root": root,
        "crs_horizontal": "EPSG:25833",
        "crs_vertical": "ellipsoidal",
        "angle_unit": "deg",
        "allow_ballpark_vertical": False,
        "cameras": {"camera": CALIBRATION},
        "images": IMAGES,
        "points": (
            PointRecord("101", "control", 460000.0, 5550000.0, 300.0),
            PointRecord("102", "control", 460900.0, 5550050.0, 310.0),
        ),
        "observations": (ImageObservation("a.tif", "101", 10.0, 20.0),),
        "fiducials": {"a.tif": {"1": (100.0, 200.0)}},
        "approximate": {},
    }
    base.update(changes)
    return BlockInputs(**base)


SUMS = {n: f"{i:064x}" for i, n in enumerate(IMAGES)}


def _keys(inputs: BlockInputs, options: JobOptions | None = None, **kw: Any) -> dict[str, str]:
    return stage_keys(
        inputs,
        options or JobOptions(),
        checksums=kw.get("checksums", SUMS),
        versions=kw.get("versions", VERSIONS),
    )


def _changed(a: dict[str, str], b: dict[str, str]) -> list[str]:
    return [s for s in CACHED_STAGES if a[s] != b[s]]


def test_each_input_a_stage_reads_changes_its_key_and_the_later_ones(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    base = _keys(inputs)
    assert len(set(base.values())) == 4
    assert _keys(_inputs(tmp_path)) == base  # equal inputs, equal keys
    everything = list(CACHED_STAGES)
    # An image's checksum, a camera, a measured fiducial mark, the image-camera assignment:
    assert _changed(base, _keys(inputs, checksums={**SUMS, "b.tif": "f" * 64})) == everything
    other_cam = dataclasses.replace(CALIBRATION, focal_mm=CALIBRATION.focal_mm + 0.001)
    assert _changed(base, _keys(_inputs(tmp_path, cameras={"camera": other_cam}))) == everything
    moved = {"a.tif": {"1": (100.0, 200.25)}}
    assert _changed(base, _keys(_inputs(tmp_path, fiducials=moved))) == everything
    renamed = _inputs(tmp_path, cameras={"rc30": CALIBRATION})
    assert _changed(base, _keys(renamed)) == everything
    # Options: of interior, of extraction, of matching, of the SfM.
    opt = JobOptions(interior=InteriorJobOptions(transform="projective"))
    assert _changed(base, _keys(inputs, opt)) == everything
    opt = JobOptions(matching=MatchingJobOptions(max_features=4000))
    assert _changed(base, _keys(inputs, opt)) == ["features", "matching", "sfm"]
    opt = JobOptions(matching=MatchingJobOptions(strategy="sequential"))
    assert _changed(base, _keys(inputs, opt)) == ["matching", "sfm"]
    assert _changed(base, _keys(inputs, JobOptions(min_points_per_image=40))) == ["sfm"]
    # A version: of pycolmap, of the code.
    assert _changed(base, _keys(inputs, versions={**VERSIONS, "pycolmap": "4.3"})) == everything
    assert _changed(base, _keys(inputs, versions={**VERSIONS, "code": "abd"})) == everything


def test_control_sigmas_and_adjustment_options_change_no_key(tmp_path: Path) -> None:
    inputs = _inputs(tmp_path)
    base = _keys(inputs)
    control = (
        PointRecord("101", "control", 460000.0, 5550000.0, 302.0, "xyz", 2.0, 3.0),
        PointRecord("103", "check", 460100.0, 5550100.0, 301.0),
    )
    obs = (ImageObservation("b.tif", "101", 11.0, 21.0, 0.2),)
    assert _keys(_inputs(tmp_path, points=control, observations=obs)) == base
    opt = JobOptions(
        adjustment=AdjustmentJobOptions(image_sigma_um=2.0, robust="huber"),
        control_tolerance_m=2.0,
        control_observation_tolerance_px=9.0,
    )
    assert _keys(inputs, opt) == base
    # GNSS positions enter only spatial matching (and what follows it).
    gnss = {"a.tif": ApproximateOrientation(460000.0, 5550000.0, 1800.0, 5.0)}
    assert _keys(_inputs(tmp_path, approximate=gnss)) == base
    spatial = JobOptions(matching=MatchingJobOptions(strategy="spatial"))
    with_gnss = _keys(_inputs(tmp_path, approximate=gnss), spatial)
    assert _changed(_keys(inputs, spatial), with_gnss) == ["matching", "sfm"]


# ----------------------------------------------------------------------------- the store


def _work(root: Path, files: dict[str, bytes]) -> Path:
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    return root


KEY = "a" * 64


def test_an_entry_restores_byte_for_byte_and_its_marker_last(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "cache", max_bytes=10**6)
    files = {
        "stages/sfm.json": b'{"x": 1}',
        "stages/sfm.npz": b"\x00" * 300,
        "colmap/m/a.bin": b"b",
    }
    src = _work(tmp_path / "w1", files)
    assert not cache.has(KEY)
    assert cache.restore(KEY, tmp_path / "w2") is None
    assert cache.put(KEY, stage="sfm", src=src, files=list(files))
    assert cache.has(KEY)
    assert not cache.put(KEY, stage="sfm", src=src, files=list(files))  # stored once
    order: list[str] = []
    real_replace = os.replace

    def replace(a: Any, b: Any) -> None:
        order.append(Path(b).relative_to(tmp_path / "w2").as_posix())
        real_replace(a, b)

    dest = tmp_path / "w2"
    os.replace = replace  # type: ignore[assignment]
    try:
        got = cache.restore(KEY, dest, last="stages/sfm.json")
    finally:
        os.replace = real_replace
    assert sorted(got or []) == sorted(files)
    assert order[-1] == "stages/sfm.json"
    for rel, data in files.items():
        assert (dest / rel).read_bytes() == data
    assert not list(dest.rglob("*.restore"))


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "manifest", "no_manifest"])
def test_a_damaged_entry_is_a_miss_and_is_removed(tmp_path: Path, damage: str) -> None:
    cache = StageCache(tmp_path / "cache", max_bytes=10**6)
    files = {"stages/features.json": b"{}", "colmap/database.db": bytes(range(256)) * 8}
    cache.put(KEY, stage="features", src=_work(tmp_path / "w1", files), files=list(files))
    entry = tmp_path / "cache" / "entries" / KEY
    db = entry / "files" / "colmap" / "database.db"
    if damage == "flip":
        data = bytearray(db.read_bytes())
        data[100] ^= 1
        db.write_bytes(bytes(data))
    elif damage == "truncate":
        db.write_bytes(db.read_bytes()[:-1])
    elif damage == "delete":
        db.unlink()
    elif damage == "manifest":
        (entry / "manifest.json").write_text('{"files": [', "utf-8")
    else:
        (entry / "manifest.json").unlink()
    dest = tmp_path / "w2"
    dest.mkdir()
    assert cache.restore(KEY, dest) is None
    assert [p for p in dest.rglob("*") if p.is_file()] == []  # nothing half-restored
    assert not entry.exists() or damage == "no_manifest"
    assert not cache.has(KEY)


def test_a_half_written_entry_is_never_used(tmp_path: Path) -> None:
    # A write that died leaves its files under tmp/, never under the entry's name.
    cache = StageCache(tmp_path / "cache", max_bytes=10**6)
    files = {"stages/interior.json": b"{}"}
    src = _work(tmp_path / "w1", files)
    real_rename = os.rename

    def die(a: Any, b: Any) -> None:
        raise KeyboardInterrupt

    os.rename = die  # type: ignore[assignment]
    try:
        with pytest.raises(KeyboardInterrupt):
            cache.put(KEY, stage="interior", src=src, files=list(files))
    finally:
        os.rename = real_rename
    assert not cache.has(KEY)
    assert cache.restore(KEY, tmp_path / "w2") is None
    assert list((tmp_path / "cache" / "tmp").iterdir()) == []
    assert cache.put(KEY, stage="interior", src=src, files=list(files))


def _put(cache: StageCache, root: Path, key: str, size: int, used: float) -> None:
    src = _work(root / key[:4], {"stages/x.json": b"z" * size})
    assert cache.put(key, stage="x", src=src, files=["stages/x.json"])
    t = used
    os.utime(cache.entries_dir / key / ".used", (t, t))


def test_eviction_keeps_the_size_bound_least_recently_used_first(tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "cache", max_bytes=3500)
    now = time.time()
    k1, k2, k3, k4 = ("1" * 64, "2" * 64, "3" * 64, "4" * 64)
    _put(cache, tmp_path, k1, 1000, now - 400)
    _put(cache, tmp_path, k2, 1000, now - 300)
    _put(cache, tmp_path, k3, 1000, now - 200)
    assert cache.size() == 3000
    # Reusing k1 makes it the most recent: the next write evicts k2, the least recently used.
    assert cache.restore(k1, tmp_path / "r1") is not None
    _put(cache, tmp_path, k4, 1000, now)
    assert [cache.has(k) for k in (k1, k2, k3, k4)] == [True, False, True, True]
    assert cache.size() <= 3500
    # An entry that a run is restoring (pinned) is not evicted; the next oldest goes instead.
    pin = cache.entries_dir / k3 / ".pins" / "other-run"
    pin.parent.mkdir()
    pin.touch()
    os.utime(cache.entries_dir / k3 / ".used", (now - 1000, now - 1000))
    _put(cache, tmp_path, "5" * 64, 1000, now + 1)
    assert cache.has(k3)
    assert cache.size() <= 3500
    # An entry larger than the whole cache is not stored.
    big = _work(tmp_path / "big", {"stages/x.json": b"z" * 4000})
    assert not cache.put("6" * 64, stage="x", src=big, files=["stages/x.json"])
    assert not cache.has("6" * 64)


def test_snapshot_names_the_files_a_stage_made_or_changed(tmp_path: Path) -> None:
    _work(tmp_path, {"stages/a.json": b"1", "colmap/database.db": b"12", "block/images/x": b"i"})
    before = snapshot(tmp_path)
    time.sleep(0.01)
    _work(tmp_path, {"colmap/database.db": b"123", "stages/b.json": b"{}"})
    assert changed_files(before, snapshot(tmp_path)) == ["colmap/database.db", "stages/b.json"]


# ----------------------------------------------------------------------------- the pipeline


class FakeStages:
    """Stand-in stages: each writes a file derived from what it reads and records its run."""

    def __init__(self) -> None:
        self.ran: list[str] = []
        self.fail: str | None = None
        self.sfm_reads_control = False

    def make(self, name: str) -> Any:
        def stage(ctx: StageContext) -> None:
            self.ran.append(name)
            if name == "ingest":
                ctx.warnings.append("control point '105' is measured in no image")
            if name == "features":
                for i in range(3):
                    ctx.report_progress((i + 1) / 3, f"{i + 1} of 3 images extracted")
            if name == "sfm" and self.sfm_reads_control:
                ctx.warnings.append(f"{len(ctx.inputs.points)} control points")
            reads: dict[str, Any] = {
                "interior": lambda: ctx.options.interior.transform,
                "features": lambda: ctx.options.matching.max_features,
                "matching": lambda: ctx.options.matching.strategy,
                "absolute": lambda: [p.Z for p in ctx.inputs.points],
            }
            payload = reads[name]() if name in reads else name
            folder = ctx.workdir / ("colmap" if name in ("features", "matching") else name)
            folder.mkdir(parents=True, exist_ok=True)
            with (folder / "out.txt").open("a") as fh:
                fh.write(f"{name}:{payload}\n")
            if name == self.fail:
                ctx.warnings.append("point 101: its rays disagree by 190 px")
                raise StageFailed("spatial similarity fit: no convergence", stage=name)
            ctx.save({"payload": payload}, {"x": __import__("numpy").arange(3)})

        return stage


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> FakeStages:
    f = FakeStages()
    for name, _ in STAGES:
        monkeypatch.setattr(stage_module, name, f.make(name))
    monkeypatch.setattr("workers.cache.runtime_versions", lambda: VERSIONS)
    (tmp_path / "block" / "images").mkdir(parents=True)
    for i, n in enumerate(IMAGES):
        (tmp_path / "block" / "images" / n).write_bytes(bytes([i]) * 100)
    return f


def test_a_control_edit_reuses_interior_to_sfm(fake: FakeStages, tmp_path: Path) -> None:
    cache = StageCache(tmp_path / "cache", max_bytes=10**7)
    inputs = _inputs(tmp_path / "block")
    first = run_pipeline(inputs, tmp_path / "w1", cache=cache)
    assert first.cached == ()
    assert fake.ran == [s for s, _ in STAGES]
    fake.ran.clear()
    moved = (PointRecord("101", "control", 460000.0, 5550000.0, 301.5),)
    second = run_pipeline(_inputs(tmp_path / "block", points=moved), tmp_path / "w2", cache=cache)
    assert second.cached == CACHED_STAGES
    assert fake.ran == ["ingest", "absolute", "adjust", "report"]
    assert [r.source for r in second.stages] == [
        "computed", "cache", "cache", "cache", "cache", "computed", "computed", "computed"
    ]  # fmt: skip
    for rel in ("colmap/out.txt", "sfm/out.txt", "stages/sfm.npz", "stages/features.npz"):
        assert (tmp_path / "w2" / rel).read_bytes() == (tmp_path / "w1" / rel).read_bytes()
    meta = json.loads((tmp_path / "w2" / "stages" / "sfm.json").read_text())
    assert meta["_cache"]["key"] == (tmp_path / "w1" / "stages" / "sfm.key").read_text()
    assert "absolute:[301.5]" in (tmp_path / "w2" / "absolute" / "out.txt").read_text()
    # Another matching strategy: interior and features come from the cache, matching runs on.
    fake.ran.clear()
    seq = JobOptions(matching=MatchingJobOptions(strategy="sequential"))
    third = run_pipeline(inputs, tmp_path / "w3", seq, cache=cache)
    assert third.cached == ("interior", "features")
    assert fake.ran == ["ingest", "matching", "sfm", "absolute", "adjust", "report"]
    # features' output file, extended by this run's matching: not the first run's matching.
    assert (tmp_path / "w3" / "colmap" / "out.txt").read_text().splitlines() == [
        "features:8192",
        "matching:sequential",
    ]


def test_a_work_folder_resumed_with_other_inputs_feeds_no_cache(
    fake: FakeStages, tmp_path: Path
) -> None:
    cache = StageCache(tmp_path / "cache", max_bytes=10**7)
    inputs = _inputs(tmp_path / "block")
    run_pipeline(inputs, tmp_path / "w1", cache=cache, stop_after="features")
    (tmp_path / "block" / "images" / "b.tif").write_bytes(b"another scan")
    changed = _inputs(tmp_path / "block")
    run_pipeline(changed, tmp_path / "w1", cache=cache)  # interior, features resumed: stale
    keys = stage_keys(changed, JobOptions())
    assert not any(cache.has(keys[s]) for s in CACHED_STAGES)
    # A fresh folder with the new scan misses and runs every stage.
    fake.ran.clear()
    assert run_pipeline(changed, tmp_path / "w2", cache=cache).cached == ()
    assert fake.ran == [s for s, _ in STAGES]


def test_a_failed_stage_reports_its_warnings_and_those_before(
    fake: FakeStages, tmp_path: Path
) -> None:
    fake.fail = "absolute"
    seen: list[PipelineStatus] = []
    with pytest.raises(StageFailed, match="absolute: spatial similarity"):
        run_pipeline(_inputs(tmp_path / "block"), tmp_path / "w", status=seen.append)
    last = seen[-1]
    assert last.stage == "absolute"
    assert [(r.stage, r.status) for r in last.stages][-2:] == [
        ("sfm", "done"),
        ("absolute", "failed"),
    ]
    assert last.warnings == [
        "control point '105' is measured in no image",
        "point 101: its rays disagree by 190 px",
    ]
    progress = [(s.stage, s.progress, s.detail) for s in seen if s.stage == "features"]
    fractions = [p for _, p, _ in progress]
    assert fractions == sorted(fractions)
    assert "2 of 3 images extracted" in [d for _, _, d in progress]


def test_the_time_left_follows_the_pace_of_the_work_done() -> None:
    eta = EtaEstimator({"a": 0.1, "b": 0.4, "c": 0.5})
    assert eta.estimate("a", 0.5, 1.0) is None  # too little to tell
    eta.finished("a", 10.0)  # 10 s for 0.1
    assert eta.estimate("b", 0.5, 20.0) == pytest.approx(30.0 / 0.3 * 0.7)
    eta2 = EtaEstimator({"a": 0.1, "b": 0.4, "c": 0.5})
    eta2.skipped("b")  # from the cache: neither pace nor work left
    eta2.finished("a", 10.0)
    assert eta2.estimate(None, 0.0, 0.0) == pytest.approx(50.0)


def test_a_stage_that_reads_inputs_its_key_does_not_cover_is_not_cached(
    fake: FakeStages, tmp_path: Path
) -> None:
    # Should the SfM stage come to use the control (e.g. to join a separate model), a control
    # edit must not reuse its output: such a run stores no sfm entry.
    fake.sfm_reads_control = True
    cache = StageCache(tmp_path / "cache", max_bytes=10**7)
    inputs = _inputs(tmp_path / "block")
    run_pipeline(inputs, tmp_path / "w1", cache=cache)
    keys = stage_keys(inputs, JobOptions())
    assert [cache.has(keys[s]) for s in CACHED_STAGES] == [True, True, True, False]
    assert not (tmp_path / "w1" / "stages" / "sfm.key").exists()
    fake.ran.clear()
    moved = (PointRecord("101", "control", 460000.0, 5550000.0, 301.5),)
    again = run_pipeline(_inputs(tmp_path / "block", points=moved), tmp_path / "w2", cache=cache)
    assert again.cached == ("interior", "features", "matching")
    assert "sfm" in fake.ran


def test_a_failed_stage_says_what_it_was_doing(fake: FakeStages, tmp_path: Path) -> None:
    fake.fail = "features"
    seen: list[PipelineStatus] = []
    with pytest.raises(StageFailed):
        run_pipeline(_inputs(tmp_path / "block"), tmp_path / "w", status=seen.append)
    assert seen[-1].stage == "features"
    assert seen[-1].detail == "3 of 3 images extracted"
    assert seen[-1].stages[-1].status == "failed"


def test_a_work_folder_written_by_other_code_is_recomputed_from_there(
    fake: FakeStages, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stage's output records the digest of the code that wrote it: the same code resumes
    the work folder; other code (an upgrade between a job's runs, whose outputs it may not
    read the same) runs that stage and every later one again, from the first stage it did
    not write. An output without a digest (written before they had one) counts as other code."""
    inputs = _inputs(tmp_path / "block")
    work = tmp_path / "w"
    first = run_pipeline(inputs, work)
    assert [r.source for r in first.stages] == ["computed"] * 8
    assert json.loads((work / "stages" / "sfm.json").read_text())["_code"] == code_digest()
    fake.ran.clear()
    again = run_pipeline(inputs, work)
    assert fake.ran == []
    assert [r.source for r in again.stages] == ["resumed"] * 8
    # stop_after ends a resumed run there too.
    partial = run_pipeline(inputs, work, stop_after="matching")
    assert [r.stage for r in partial.stages] == ["ingest", "interior", "features", "matching"]
    # The matching stage as another version of the code wrote it.
    meta = json.loads((work / "stages" / "matching.json").read_text())
    meta["_code"] = "0" * 64
    (work / "stages" / "matching.json").write_text(json.dumps(meta))
    third = run_pipeline(inputs, work)
    assert fake.ran == ["matching", "sfm", "absolute", "adjust", "report"]
    assert [r.source for r in third.stages] == ["resumed"] * 3 + ["computed"] * 5
    # Without a digest: the same.
    fake.ran.clear()
    meta = json.loads((work / "stages" / "adjust.json").read_text())
    del meta["_code"]
    (work / "stages" / "adjust.json").write_text(json.dumps(meta))
    run_pipeline(inputs, work)
    assert fake.ran == ["adjust", "report"]
