"""The interior stage on synthetic film blocks whose fiducial marks are not the default 1 mm dots.

The blocks are written by ``aerotri synth`` (workers.synth.write_block) with other mark shapes,
sizes and polarities; each scan's true ``pixel_from_film`` is in truth/block.json, so every
detected mark is compared with where it was drawn. Only ingest and interior run (no pycolmap);
slow because the scans are rendered.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from service.options import JobOptions
from workers.block import read_block
from workers.errors import StageFailed
from workers.pipeline import run_pipeline
from workers.synth import write_block

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ring_block(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 120 um scans of bright 3 mm crosses in a ring (the default is a dark 1.2 mm dot)."""
    out = tmp_path_factory.mktemp("marks") / "block"
    write_block(
        out,
        seed=11,
        strips=1,
        images_per_strip=3,
        camera="film",
        scan_px=2000,
        fiducial_shape="cross_ring",
        fiducial_size_mm=3.0,
        fiducial_polarity="bright",
    )
    return out


def _truth(block: Path) -> dict[str, dict[str, np.ndarray]]:
    """Image -> mark -> true (col, row) of every fiducial."""
    info = json.loads((block / "truth" / "block.json").read_text())
    fids = read_block(block).cameras
    (cam,) = fids.values()
    out = {}
    for im in info["images"]:
        P = np.array(im["scan"]["pixel_from_film"])
        out[im["name"]] = {
            k: (P @ np.array([x, y, 1.0]))[:2] for k, (x, y) in cam.fiducials_mm.items()
        }
    return out


def _run(block: Path, work: Path) -> dict[str, Any]:
    run_pipeline(read_block(block), work, JobOptions(), stop_after="interior")
    images: dict[str, Any] = json.loads((work / "stages" / "interior.json").read_text())["images"]
    return images


def _rms(entry: dict[str, Any], truth: dict[str, np.ndarray]) -> float:
    marks = entry["fiducials"]["marks"]
    assert sorted(marks) == sorted(truth)
    err = np.array([np.subtract(m["px"], truth[k]) for k, m in marks.items()])
    return float(np.sqrt(np.mean(err**2)))


def test_other_marks_are_detected_and_the_mark_is_learned(ring_block: Path, tmp_path: Path) -> None:
    """No template given: the first scan is searched for every kind and size; its mark is cut
    out and finds the marks of the other scans. Every mark within 0.3 px RMS of the truth."""
    images = _run(ring_block, tmp_path / "work")
    truth = _truth(ring_block)
    names = sorted(images)
    for name in names:
        assert _rms(images[name], truth[name]) <= 0.3, name
        assert images[name]["fiducials"]["rejected"] == []
    assert "mark" not in images[names[0]]
    for name in names[1:]:
        assert images[name]["mark"]["learned_from"] == f"detected marks of image '{names[0]}'"
        assert images[name]["mark"]["polarity"] == "bright"
        assert images[name]["mark"]["diameter_mm"] == pytest.approx(3.0, rel=0.2)


def test_user_marks_of_one_image_teach_the_rest(ring_block: Path, tmp_path: Path) -> None:
    """The fiducials of the last image measured by a user (fiducials.csv, as the fiducials route
    writes it; truth + 0.4 px noise): the stage cuts the mark out there and detects the other
    images' marks with it."""
    block = tmp_path / "block"
    shutil.copytree(ring_block, block)
    truth = _truth(block)
    names = sorted(truth)
    taught = names[-1]
    rng = np.random.default_rng(3)
    with (block / "fiducials.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["image", "mark", "col", "row"])
        for k, xy in truth[taught].items():
            c, r = xy + rng.normal(0.0, 0.4, 2)
            w.writerow([taught, k, f"{c:.3f}", f"{r:.3f}"])
    images = _run(block, tmp_path / "work")
    assert "mark" not in images[taught]  # its marks are the user's
    for name in names[:-1]:
        assert images[name]["mark"]["learned_from"] == f"user marks of image '{taught}'"
        assert _rms(images[name], truth[name]) <= 0.3, name


@pytest.mark.parametrize("scan_px", [600, 800, 1000])
def test_coarse_scans_of_the_default_camera(scan_px: int, tmp_path: Path) -> None:
    """Issue 10: film scans at 800 px lost 6 of 8 marks with the old fiducial detector. Every
    mark of the default synthetic film camera (dark 1.2 mm dots) at 600, 800 and 1000 px
    (400, 300, 240 um per pixel) is found, within 0.3 px RMS of where it was drawn (measured
    on this machine: 0.02 px RMS, at most 0.05 px, on 2 x 4 blocks of seeds 0 and 1)."""
    block = tmp_path / "block"
    write_block(block, seed=5, strips=1, images_per_strip=2, camera="film", scan_px=scan_px)
    images = _run(block, tmp_path / "work")
    truth = _truth(block)
    for name in sorted(truth):
        assert _rms(images[name], truth[name]) <= 0.3, name
        assert images[name]["fiducials"]["rejected"] == []


def test_a_tiny_film_scan_fails_with_its_name(tmp_path: Path) -> None:
    """Issue 10: on 64 x 48 px film images the detector emitted a RuntimeWarning (invalid
    value in divide), an internal error under warnings-as-errors (as pytest runs here). A
    scan too small to show its marks fails the stage with a StageFailed naming the image and
    its size (no warning: pytest's ``filterwarnings = error``), as does one too small to hold a
    film frame at all."""
    block = tmp_path / "block"
    write_block(block, seed=2, strips=1, images_per_strip=2, camera="film", scan_px=300)
    first = sorted((block / "images").iterdir())[0]
    scan = cv2.imread(str(first), cv2.IMREAD_GRAYSCALE)
    for size in ((64, 48), (12, 10)):
        cv2.imwrite(str(first), cv2.resize(scan, size, interpolation=cv2.INTER_AREA))
        work = tmp_path / f"work{size[0]}"
        with pytest.raises(StageFailed) as info:
            run_pipeline(read_block(block), work, JobOptions(), stop_after="interior")
        assert info.value.stage == "interior"
        assert f"image '{first.name}' ({size[0]} x {size[1]} px)" in str(info.value)
