"""Write a block folder: the one writer of the layout that :mod:`.reader` reads.

Every file of the layout has its writer here (project.json, the camera files, images/,
points.csv, observations.csv, fiducials.csv, approximate.csv); :func:`write_block` writes a
whole :class:`~.reader.BlockInputs` with them. ``aerotri synth`` (workers.synth) and the worker
(the job's inputs as a block folder in its work folder, workers.worker) write through them, so
that what is written is what :func:`~.reader.read_block` reads:
``read_block(write_block(out, read_block(x)))`` equals ``read_block(x)`` but for ``root``.

Each file is written whole through a temporary file and a rename (:func:`atomic_write_text`),
so a reader never sees half a file. JSON is indented by 2 with a final newline; CSV rows end in
``\\n``; numbers of fiducials.csv and approximate.csv are written by ``repr`` (they read back to
the same float).
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from service.formats.protocol_text import write_protocol_text
from service.formats.tables import (
    ImageObservation,
    PointRecord,
    write_observations_csv,
    write_points_csv,
)
from service.photogrammetry.calibration import CameraCalibration

from ..store import atomic_write_bytes, atomic_write_text
from .reader import SINGLE_CAMERA, ApproximateOrientation, BlockInputs

__all__ = [
    "APPROXIMATE_COLUMNS",
    "CameraFile",
    "add_image",
    "camera_json",
    "write_approximate",
    "write_block",
    "write_cameras",
    "write_fiducials",
    "write_observations",
    "write_points",
    "write_project",
]

#: A camera as written: a calibration, or an API.md camera body as given (written as is).
CameraFile = CameraCalibration | Mapping[str, Any]

#: The columns of approximate.csv after ``image`` (all written; an absent value is empty).
APPROXIMATE_COLUMNS = ("X", "Y", "Z", "sigma_position_m", "omega", "phi", "kappa", "sigma_angle")


def _json(value: Any) -> str:
    return json.dumps(value, indent=2) + "\n"


def _csv(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def camera_json(camera: CameraFile) -> str:
    """A camera as the text of a ``.json`` camera file (the API.md camera body)."""
    body = camera.to_dict() if isinstance(camera, CameraCalibration) else dict(camera)
    return _json(body)


def write_project(
    folder: Path,
    *,
    horizontal: str,
    vertical: str,
    angle_unit: str = "deg",
    allow_ballpark_vertical: bool = False,
) -> None:
    """project.json: the CRS, the angle unit and, when allowed, ``allow_ballpark_vertical``
    (left out it reads as false)."""
    project: dict[str, Any] = {
        "crs": {"horizontal": horizontal, "vertical": vertical},
        "angle_unit": angle_unit,
    }
    if allow_ballpark_vertical:
        project["allow_ballpark_vertical"] = True
    atomic_write_text(Path(folder) / "project.json", _json(project))


def _camera_file(path_stem: Path, camera: CameraFile, *, protocol_text: bool) -> None:
    if protocol_text:
        if not isinstance(camera, CameraCalibration):
            raise TypeError(f"{path_stem.name}: a protocol text needs a CameraCalibration")
        text = write_protocol_text(calibration=camera)
        atomic_write_text(path_stem.with_suffix(".txt"), text)
    else:
        atomic_write_text(path_stem.with_suffix(".json"), camera_json(camera))


def write_cameras(
    folder: Path,
    cameras: Mapping[str, CameraFile],
    image_camera: Mapping[str, str] | None = None,
    *,
    protocol_text: bool = False,
    named: bool = False,
) -> None:
    """The block's cameras: one camera as camera.json (``protocol_text``: camera.txt in the
    seed's protocol layout), whatever its name (it reads back as ``camera``); several, or with
    ``named`` also one, as ``cameras/<name>.json|.txt`` with image_cameras.csv
    (``image_camera``: every image's camera name, in that order)."""
    folder = Path(folder)
    if not cameras:
        raise ValueError("write_cameras: no camera")
    if len(cameras) == 1 and not named:
        (camera,) = cameras.values()
        _camera_file(folder / "camera", camera, protocol_text=protocol_text)
        return
    if not image_camera:
        raise ValueError("write_cameras: several cameras need each image's camera")
    (folder / "cameras").mkdir(exist_ok=True)
    for name, camera in cameras.items():
        _camera_file(folder / "cameras" / name, camera, protocol_text=protocol_text)
    rows = [[image, cam] for image, cam in image_camera.items()]
    atomic_write_text(folder / "image_cameras.csv", _csv(["image", "camera"], rows))


def add_image(folder: Path, name: str, source: Path | bytes) -> None:
    """images/<name>: the bytes of an encoded image, or a hard link to the file ``source``
    (a copy where the file system cannot link)."""
    dest = Path(folder) / "images" / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(source, bytes):
        atomic_write_bytes(dest, source)
        return
    try:
        os.link(source, dest)
    except OSError:
        shutil.copyfile(source, dest)


def write_points(folder: Path, points: Sequence[PointRecord]) -> None:
    """points.csv (service.formats.tables)."""
    atomic_write_text(Path(folder) / "points.csv", write_points_csv(list(points)))


def write_observations(folder: Path, observations: Sequence[ImageObservation]) -> None:
    """observations.csv (service.formats.tables)."""
    atomic_write_text(Path(folder) / "observations.csv", write_observations_csv(list(observations)))


def write_fiducials(folder: Path, fiducials: Mapping[str, Mapping[str, Sequence[float]]]) -> None:
    """fiducials.csv: image -> mark -> (col, row) of the measured marks; none writes no file."""
    rows = [
        [image, mark, repr(float(xy[0])), repr(float(xy[1]))]
        for image, marks in fiducials.items()
        for mark, xy in marks.items()
    ]
    if rows:
        atomic_write_text(
            Path(folder) / "fiducials.csv", _csv(["image", "mark", "col", "row"], rows)
        )


def write_approximate(folder: Path, approximate: Mapping[str, ApproximateOrientation]) -> None:
    """approximate.csv: every image's GNSS position (and IMU angles); none writes no file."""
    if not approximate:
        return

    def cell(v: float | None) -> str:
        return "" if v is None else repr(float(v))

    rows = []
    for image, a in approximate.items():
        om, ph, ka = a.angles if a.angles is not None else (None, None, None)
        values = (a.X, a.Y, a.Z, a.sigma_position_m, om, ph, ka, a.sigma_angle)
        rows.append([image, *(cell(v) for v in values)])
    atomic_write_text(Path(folder) / "approximate.csv", _csv(["image", *APPROXIMATE_COLUMNS], rows))


def write_block(
    folder: Path | str,
    inputs: BlockInputs,
    *,
    images: Mapping[str, Path | bytes] | None = None,
    protocol_text: bool = False,
) -> Path:
    """Write ``inputs`` as a block folder ``folder`` (created; it must not hold another block).

    ``images`` gives each image's file or bytes (default: the files of ``inputs.image_dir``,
    linked). Cameras go to camera.json / cameras/*.json (``protocol_text``: the seed's protocol
    layout, .txt). Returns ``folder``."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    write_project(
        folder,
        horizontal=inputs.crs_horizontal,
        vertical=inputs.crs_vertical,
        angle_unit=inputs.angle_unit,
        allow_ballpark_vertical=inputs.allow_ballpark_vertical,
    )
    used = inputs.camera_names
    write_cameras(
        folder,
        {name: inputs.cameras[name] for name in used},
        {n: inputs.image_camera[n] for n in inputs.images},
        protocol_text=protocol_text,
        named=used != (SINGLE_CAMERA,),
    )
    given = images or {}
    for name in inputs.images:
        add_image(folder, name, given[name] if name in given else inputs.image_dir / name)
    write_points(folder, inputs.points)
    write_observations(folder, inputs.observations)
    write_fiducials(folder, inputs.fiducials)
    write_approximate(folder, inputs.approximate)
    return folder
