"""Control as surveyors have it, end to end on a small synthetic digital block (slow: pycolmap).

One SfM run; the variants change only points.csv and observations.csv (from ``aerotri synth``
blocks of the same seed with other control options, whose images are not rendered:
tests/synth_cache.py) and re-run absolute, adjust and report.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from service.options import JobOptions, MatchingJobOptions
from tests.synth_cache import SynthCache
from tests.workers.test_pipeline import _accuracy, _write_gnss
from workers.block import read_block
from workers.errors import InputError
from workers.pipeline import run_pipeline

pytestmark = pytest.mark.slow

OPTIONS = JobOptions(matching=MatchingJobOptions(max_features=3000))
BASE = dict(seed=7, strips=2, images_per_strip=4, camera="digital", scan_px=900)


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory, synth_blocks: SynthCache) -> tuple[Path, Path]:
    block = synth_blocks.block(**BASE)
    work = tmp_path_factory.mktemp("ctl_run")
    run_pipeline(read_block(block), work, OPTIONS)
    return block, work


def _variant(
    base: tuple[Path, Path], tmp: Path, synth_blocks: SynthCache, **control: object
) -> tuple[Path, Path, dict]:
    """The base block with the control of a synth block of other control options (its
    tables: the images are the base block's)."""
    src = synth_blocks.tables(**BASE, **control, targets=False)
    block = tmp / "block"
    shutil.copytree(base[0], block)
    for name in ("points.csv", "observations.csv"):
        shutil.copy(src / name, block / name)
    truth = json.loads((src / "truth" / "block.json").read_text())
    work = tmp / "work"
    shutil.copytree(base[1], work)
    for stage in ("absolute", "adjust", "report"):
        for f in (work / "stages").glob(f"{stage}.*"):
            f.unlink()
    return block, work, truth


def test_mislabelled_measurement_is_named(
    base: tuple[Path, Path], tmp_path: Path, synth_blocks: SynthCache
) -> None:
    """A measurement listed under a neighbouring point's name (its point then has 3 rays, 2
    good: the case of the report) is dropped and named, no good ray dropped, and the block is
    as good as with the clean control (the base run, same tie points)."""
    block, work, truth = _variant(base, tmp_path, synth_blocks, mislabelled=1)
    (bad,) = truth["mislabelled"]
    result = run_pipeline(read_block(block), work, OPTIONS)
    warnings = result.report["warnings"]
    named = [w for w in warnings if bad["listed_as"] in w and bad["image"] in w and "dropped" in w]
    assert named, warnings
    assert not [w for w in warnings if w.startswith("weak datum")]  # good control: no word
    absm = json.loads((work / "stages" / "absolute.json").read_text())
    assert [(d["image"], d["point"]) for d in absm["dropped_observations"]] == [
        (bad["image"], bad["listed_as"])
    ]
    assert absm["excluded_control"] == []
    rays = absm["ray_tests"][bad["listed_as"]]
    assert len(rays["images"]) >= 3
    assert bad["image"] not in rays["used"]
    acc, ref = _accuracy(block, work), _accuracy(base[0], base[1])
    print("mislabelled:", named, "\naccuracy:", acc, "\nreference:", ref)
    assert acc["oriented"] == acc["images"]
    assert acc["centre"] <= 1.3 * ref["centre"] + 0.1


def test_handheld_gps_control_is_used_with_its_sigma(
    base: tuple[Path, Path], tmp_path: Path, synth_blocks: SynthCache
) -> None:
    """Handheld-GPS control: 2 m noise and sigma, heights at a third of the points (the
    rest components 'xy', no Z in points.csv): no point excluded by a fixed tolerance, the
    similarity converges, the results carry null for a height not given."""
    block, work, _ = _variant(
        base, tmp_path, synth_blocks, control_sigma_m=2.0, control_components="xy,xy,xyz"
    )
    assert any(p.Z is None for p in read_block(block).points)
    result = run_pipeline(read_block(block), work, OPTIONS)
    absm = json.loads((work / "stages" / "absolute.json").read_text())
    assert absm["excluded_control"] == []
    assert absm["dropped_observations"] == []
    adj = json.loads((work / "stages" / "adjust.json").read_text())
    xy_pts = [p for p in adj["points"] if p["role"] == "control" and p["given"]["Z"] is None]
    assert xy_pts
    assert all(p["residual"]["dZ"] is None for p in xy_pts)
    assert all(p["residual"]["dX"] is not None for p in xy_pts)
    acc = _accuracy(block, work)
    weak = [w for w in result.report["warnings"] if w.startswith("weak datum")]
    print("handheld:", acc, "\nsimilarity tests:", absm["similarity_tests"], "\n", weak)
    assert acc["oriented"] == acc["images"]


def test_nearly_collinear_control_without_heights_names_the_weak_rotation(
    base: tuple[Path, Path], tmp_path: Path, synth_blocks: SynthCache
) -> None:
    """Control nearly on a line, 2 m handheld GPS, heights at every third point: the job
    names the rotation about the line with its sigma, or refuses with the reason."""
    block, work, _ = _variant(
        base,
        tmp_path,
        synth_blocks,
        control="line",
        control_sigma_m=2.0,
        control_components="xy,xy,xyz",
    )
    try:
        result = run_pipeline(read_block(block), work, OPTIONS)
    except InputError as exc:
        refused = exc
    else:
        refused = None
    if refused is not None:
        assert refused.code in ("weak_control", "too_few_control"), refused
        assert "line" in str(refused), refused
        print("refused:", refused)
        return
    weak = [w for w in result.report["warnings"] if w.startswith("weak datum")]
    assert any("line on which the control points lie" in w for w in weak), result.report["warnings"]
    print("weak:", weak)


def test_control_without_heights_refuses_or_uses_gnss(
    base: tuple[Path, Path], tmp_path: Path, synth_blocks: SynthCache
) -> None:
    """Planimetric control only (a gcp_list.txt of zero heights): the job refuses in the
    absolute stage with the reason; with GNSS positions of the images it uses them instead
    and says so."""
    block, work, _ = _variant(
        base, tmp_path, synth_blocks, control_sigma_m=2.0, control_components="xy"
    )
    with pytest.raises(InputError, match="no control point has a height") as info:
        run_pipeline(read_block(block), work, OPTIONS)
    assert info.value.stage == "absolute"
    _write_gnss(block, 0.5, imu=False, seed=1)
    result = run_pipeline(read_block(block), work, OPTIONS)
    assert any("GNSS positions used" in w for w in result.report["warnings"])
    acc = _accuracy(block, work)
    print("xy control + GNSS:", acc)
    assert acc["oriented"] == acc["images"]
