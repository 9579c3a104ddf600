"""Variance components and control point tests through the whole pipeline (slow: pycolmap).

A 2 x 4 film block rendered by ``aerotri synth`` (scan 1000 px, control and check
measurements with 0.2 px noise) is run once; the variants change only the control file or
the stated sigmas and resume from stage 'ingest' (the images, features, matches and the SfM
model are unchanged). The truth is the renderer's (truth/ in the block folder).

The images are test_pipeline's film block's (the measurement noise does not change them:
tests/synth_cache.py), and so are the pipeline options: the first run takes its features,
matches and SfM model from the session's stage cache when test_pipeline ran before.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.options import AdjustmentJobOptions, JobOptions, MatchingJobOptions
from tests.synth_cache import FILM_2X4, SynthCache
from workers.block import read_block
from workers.cache import StageCache
from workers.pipeline import PipelineResult, run_pipeline

from .test_pipeline import _rows, _write_rows

pytestmark = pytest.mark.slow

OPTIONS = JobOptions(matching=MatchingJobOptions(max_features=4000))
ELEMENTS = ("X", "Y", "Z", "omega", "phi", "kappa")


def _exterior(block: Path, work: Path) -> dict[str, float]:
    """RMS of the centre (in GSD) and angle errors against the truth, and the RMS of
    error / reported sigma of the centres and of the angles."""
    gsd = float(json.loads((block / "truth" / "block.json").read_text())["gsd_m"])
    t = {r["image"]: r for r in _rows(block / "truth" / "exterior.csv")}
    e = {r["image"]: r for r in _rows(work / "results" / "exterior.csv")}
    err = np.array([[float(e[n][c]) - float(t[n][c]) for c in ELEMENTS] for n in e])
    sig = np.array([[float(e[n][f"sigma_{c}"]) for c in ELEMENTS] for n in e])
    z = err / sig
    return {
        "centre": float(np.sqrt(np.mean(err[:, :3] ** 2))) / gsd,
        "angle": float(np.sqrt(np.mean(err[:, 3:] ** 2))),
        "z_centre": float(np.sqrt(np.mean(z[:, :3] ** 2))),
        "z_angle": float(np.sqrt(np.mean(z[:, 3:] ** 2))),
    }


@pytest.fixture(scope="module")
def block(tmp_path_factory: pytest.TempPathFactory, synth_blocks: SynthCache) -> Path:
    """``write_block(**FILM_2X4, noise_px=0.2)``: the shared film block's images with the
    tables (points, observations, truth) of noise_px 0.2."""
    out = tmp_path_factory.mktemp("var") / "block"
    shutil.copytree(synth_blocks.block(**FILM_2X4), out)
    tables = synth_blocks.tables(**FILM_2X4, noise_px=0.2)
    for name in ("points.csv", "observations.csv"):
        shutil.copy(tables / name, out / name)
    shutil.rmtree(out / "truth")
    shutil.copytree(tables / "truth", out / "truth")
    return out


@pytest.fixture(scope="module")
def clean_run(
    block: Path, tmp_path_factory: pytest.TempPathFactory, stage_cache: StageCache
) -> Path:
    work = tmp_path_factory.mktemp("var_run")
    run_pipeline(read_block(block), work, OPTIONS, cache=stage_cache)
    return work


def _variant(block: Path, clean_run: Path, tmp: Path) -> tuple[Path, Path]:
    b, w = tmp / "block", tmp / "work"
    shutil.copytree(block, b)
    shutil.copytree(clean_run, w)
    for f in (w / "stages").glob("*"):
        if f.stem in ("ingest", "absolute", "adjust", "report"):
            f.unlink()
    return b, w


def _run(b: Path, w: Path, options: JobOptions = OPTIONS) -> PipelineResult:
    result = run_pipeline(read_block(b), w, options)
    assert "features" in result.resumed
    return result


def test_control_measurements_stated_too_large_get_honest_sigmas(
    block: Path, clean_run: Path, tmp_path: Path
) -> None:
    """Control and check measurements good to 0.2 px, stated as 0.5 px: their group's
    factor comes out near 0.4 (measured 0.40) and is applied, and the RMS of exterior
    orientation error / reported sigma is the same as with the right sigma stated (centres
    1.56, angles 1.33 measured: one block of 8 images sharing one datum error, and the
    rendering's own systematic errors, which no stochastic model of this block has; the
    0.7-1.4 statistics are those of test_variance.py over seeded blocks). With the group
    fixed at 0.5 px the sigmas are 2.4 times larger (0.66 and 0.60: the issue)."""
    b, w = _variant(block, clean_run, tmp_path)
    rows = _rows(b / "observations.csv")
    for r in rows:
        r["sigma_px"] = "0.5"
    _write_rows(b / "observations.csv", rows)
    _run(b, w)
    rep = json.loads((w / "results" / "report.json").read_text())
    groups = {c["group"]: c for c in rep["variance_components"]}
    cm = groups["control_measurements"]
    assert cm["applied"], cm
    assert cm["apriori_sigma"] == pytest.approx(0.5)
    assert 0.3 < cm["factor"] < 0.55, cm
    assert groups["tie_measurements"]["applied"]
    assert 0.8 < rep["sigma0"] < 1.25
    acc = _exterior(b, w)
    assert 0.6 < acc["z_centre"] < 2.0, acc
    assert 0.6 < acc["z_angle"] < 2.0, acc
    # The stated sigma kept: the sigmas are too large.
    for f in (w / "stages").glob("*"):
        if f.stem in ("adjust", "report"):
            f.unlink()
    fixed = OPTIONS.model_copy(
        update={"adjustment": AdjustmentJobOptions(fixed_sigma_groups=["control_measurements"])}
    )
    _run(b, w, fixed)
    rep = json.loads((w / "results" / "report.json").read_text())
    cm = {c["group"]: c for c in rep["variance_components"]}["control_measurements"]
    assert not cm["applied"]
    assert "fixed" in cm["note"]
    acc_fixed = _exterior(b, w)
    assert acc_fixed["z_centre"] < 0.6 * acc["z_centre"], (acc_fixed, acc)
    assert acc_fixed["z_angle"] < 0.6 * acc["z_angle"], (acc_fixed, acc)


def test_wrong_control_point_is_named_and_turned_into_a_tie_point(
    block: Path, clean_run: Path, tmp_path: Path
) -> None:
    """One control point (sigma 2 cm) moved 3 GSD (7 m) in easting. The absolute stage's
    fixed leave-one-out tolerance is opened (100 m) so that the adjustment must find it:
    named in the warnings, its easting left out (it fails on its own) while its northing and
    height stay control (no easting residual in points.csv), and the exterior orientation as
    good as the clean run's (within 1.3 times; measured centres 0.236 against 0.259 GSD,
    angles 13.0 against 14.5 mdeg when the whole point became a tie point)."""
    b, w = _variant(block, clean_run, tmp_path)
    gsd = float(json.loads((block / "truth" / "block.json").read_text())["gsd_m"])
    rows = _rows(b / "points.csv")
    victim = [r for r in rows if r["role"] == "control"][1]
    victim["X"] = str(float(victim["X"]) + 3 * gsd)
    _write_rows(b / "points.csv", rows)
    result = _run(b, w, OPTIONS.model_copy(update={"control_tolerance_m": 100.0}))
    named = [w_ for w_ in result.report["warnings"] if f"'{victim['name']}'" in w_]
    assert any("X left out" in w_ and "YZ kept" in w_ for w_ in named), result.report["warnings"]
    pts = {r["name"]: r for r in _rows(w / "results" / "points.csv")}
    assert pts[victim["name"]]["used_as_control"] == "True"
    assert pts[victim["name"]]["dX"] == ""
    assert pts[victim["name"]]["dY"] != ""
    tests = {t["point"]: t for t in result.report["control_point_tests"]}
    assert tests[victim["name"]]["failed"]
    assert not any(t["failed"] for n, t in tests.items() if n != victim["name"])
    wrong, clean = _exterior(b, w), _exterior(block, clean_run)
    assert wrong["centre"] < 1.3 * clean["centre"], (wrong, clean)
    assert wrong["angle"] < 1.3 * clean["angle"], (wrong, clean)
    print(
        f"wrong easting: centres {wrong['centre']:.3f} GSD (clean {clean['centre']:.3f}), "
        f"angles {wrong['angle']:.4f} deg (clean {clean['angle']:.4f})"
    )
