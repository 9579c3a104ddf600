"""Reading a block folder: every error names the file, line, image or point."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from workers.block import read_block
from workers.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "data" / "lmk15_263790A.txt"


def _block(tmp: Path) -> Path:
    (tmp / "images").mkdir(parents=True)
    for name in ("a.tif", "b.tif"):
        cv2.imwrite(str(tmp / "images" / name), np.zeros((20, 30), np.uint8))
    shutil.copy(PROTOCOL, tmp / "camera.txt")
    (tmp / "project.json").write_text(
        json.dumps({"crs": {"horizontal": "EPSG:25833", "vertical": "ellipsoidal"}})
    )
    (tmp / "points.csv").write_text("name,role,X,Y,Z\nP1,control,460000,5550000,300\n")
    (tmp / "observations.csv").write_text("image,point,col,row\na.tif,P1,10,10\n")
    return tmp


def test_reads_a_block(tmp_path: Path) -> None:
    b = read_block(_block(tmp_path))
    assert b.images == ("a.tif", "b.tif")
    assert b.camera.focal_mm == pytest.approx(152.135)
    assert b.points[0].name == "P1"
    assert b.observations[0].image == "a.tif"
    assert b.angle_unit == "deg"
    assert b.project_crs() is not None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: (d / "camera.txt").unlink(), "no calibration protocol"),
        (lambda d: (d / "points.csv").unlink(), "points.csv: missing"),
        (lambda d: (d / "project.json").write_text("{"), "project.json line 1"),
        (
            lambda d: (d / "points.csv").write_text("name,role,X,Y,Z\nP1,control,1,2,x\n"),
            "points.csv line 2, column Z",
        ),
        (
            lambda d: (d / "observations.csv").write_text("image,point,col,row\nc.tif,P1,1,1\n"),
            "image 'c.tif'",
        ),
        (
            lambda d: (d / "observations.csv").write_text("image,point,col,row\na.tif,Q,1,1\n"),
            "point 'Q'",
        ),
        (
            lambda d: (d / "camera.txt").write_text("Konstanta kamery: -5\n"),
            "camera.txt",
        ),
        (lambda d: (d / "images" / "b.tif").unlink(), "at least 2"),
    ],
)
def test_bad_blocks_are_named(tmp_path: Path, change, message: str) -> None:  # type: ignore[no-untyped-def]
    d = _block(tmp_path)
    change(d)
    with pytest.raises(InputError, match=message):
        read_block(d)


def test_unknown_crs_is_named(tmp_path: Path) -> None:
    d = _block(tmp_path)
    (d / "project.json").write_text(json.dumps({"crs": {"horizontal": "EPSG:99999"}}))
    with pytest.raises(InputError, match=r"project.json: .*EPSG:99999"):
        read_block(d).project_crs()


def _two_cameras(tmp: Path) -> Path:
    """The block of _block with cameras/ (one .txt, one .json) and image_cameras.csv."""
    d = _block(tmp)
    (d / "cameras").mkdir()
    (d / "camera.txt").rename(d / "cameras" / "rmk.txt")
    digital = {
        "name": "frame camera",
        "kind": "digital",
        "focal_mm": 35.0,
        "principal_point_mm": [0.0, 0.0],
        "pixel_size_um": 6.0,
        "sensor_px": [30, 20],
    }
    (d / "cameras" / "dmc.json").write_text(json.dumps(digital))
    (d / "image_cameras.csv").write_text("image,camera\na.tif,rmk\nb.tif,dmc\n")
    return d


def test_reads_a_block_of_two_cameras(tmp_path: Path) -> None:
    b = read_block(_two_cameras(tmp_path))
    assert b.image_camera == {"a.tif": "rmk", "b.tif": "dmc"}
    assert b.camera_of("a.tif").focal_mm == pytest.approx(152.135)
    assert b.camera_of("b.tif").kind == "digital"
    assert b.camera_names == ("dmc", "rmk")
    with pytest.raises(InputError, match=r"2 cameras \(dmc, rmk\).*camera_of"):
        _ = b.camera


def test_a_single_camera_file_is_the_camera_of_every_image(tmp_path: Path) -> None:
    b = read_block(_block(tmp_path))
    assert b.image_camera == {"a.tif": "camera", "b.tif": "camera"}
    assert b.camera is b.camera_of("b.tif")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: (d / "image_cameras.csv").unlink(), "image_cameras.csv: missing"),
        (
            lambda d: (d / "image_cameras.csv").write_text("image,cam\na.tif,rmk\n"),
            "image_cameras.csv line 1: header must be image,camera",
        ),
        (
            lambda d: (d / "image_cameras.csv").write_text(
                "image,camera\na.tif,rmk\nb.tif,zeiss\n"
            ),
            r"image_cameras.csv line 3: unknown camera 'zeiss' for image 'b.tif'",
        ),
        (
            lambda d: (d / "image_cameras.csv").write_text("image,camera\na.tif,rmk\n"),
            r"image_cameras.csv: 1 image\(s\) of images/ not listed: b.tif",
        ),
        (
            lambda d: (d / "image_cameras.csv").write_text(
                "image,camera\na.tif,rmk\nc.tif,rmk\nb.tif,dmc\n"
            ),
            "image_cameras.csv line 3: unknown image 'c.tif'",
        ),
        (
            lambda d: (d / "image_cameras.csv").write_text(
                "image,camera\na.tif,rmk\na.tif,dmc\nb.tif,dmc\n"
            ),
            "image_cameras.csv line 3: image 'a.tif' given twice",
        ),
        (
            lambda d: (d / "cameras" / "dmc.json").write_text('{"name": "x", "kind": "digital"}'),
            "cameras/dmc.json: ",
        ),
        (lambda d: (d / "cameras" / "dmc.json").write_text("{"), "cameras/dmc.json line 1"),
        (
            lambda d: shutil.copy(d / "cameras" / "rmk.txt", d / "cameras" / "dmc.txt"),
            "camera 'dmc' is given twice",
        ),
        (
            lambda d: shutil.copy(d / "cameras" / "rmk.txt", d / "camera.txt"),
            "camera.txt and cameras/: give either one",
        ),
        (
            lambda d: [p.unlink() for p in (d / "cameras").iterdir()],
            "cameras/: no <camera name>.json",
        ),
    ],
)
def test_bad_camera_folders_are_named(tmp_path: Path, change, message: str) -> None:  # type: ignore[no-untyped-def]
    d = _two_cameras(tmp_path)
    change(d)
    with pytest.raises(InputError, match=message):
        read_block(d)
