"""Cameras (API.md "Cameras"): from a JSON protocol, from a protocol's text, from an image's
EXIF; read, list, delete. The EXIF helpers serve the image upload too."""

from __future__ import annotations

import dataclasses
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db.models import Camera, Image
from service.errors import Conflict, InvalidInput, NotFound
from service.formats.exif import (
    ExifError,
    Identity,
    camera_body_defaults,
    camera_from_exif,
    identity_of_calibration,
)
from service.formats.protocol_text import read_protocol_text
from service.ids import new_id, utcnow
from service.photogrammetry.calibration import CalibrationError, CameraCalibration
from service.repository.common import Page, commit_or_conflict, get_row, page
from service.repository.projects import get_project
from service.storage import ImageInfo, Storage, image_exif

#: Tries of a camera from EXIF whose free name another request takes at the same moment.
_FROM_IMAGE_ATTEMPTS = 3


def _calibration(body: dict[str, Any]) -> CameraCalibration:
    try:
        return CameraCalibration.from_dict(camera_body_defaults(body))
    except CalibrationError as exc:
        raise InvalidInput(str(exc), loc=["body", *exc.field.split(".")]) from exc


def camera_row(project_id: str, calib: CameraCalibration) -> Camera:
    return Camera(
        id=new_id(),
        project_id=project_id,
        name=calib.name,
        kind=calib.kind,
        body=calib.to_dict(),
        created_at=utcnow(),
    )


def _add_camera(s: Session, project_id: str, calib: CameraCalibration) -> Camera:
    get_project(s, project_id)
    if s.scalar(
        select(Camera.id).where(Camera.project_id == project_id, Camera.name == calib.name)
    ):
        raise Conflict(f"a camera named {calib.name!r} exists already in this project")
    row = camera_row(project_id, calib)
    s.add(row)
    commit_or_conflict(s, f"a camera named {calib.name!r} exists already in this project")
    return row


def exif_cameras(s: Session, project_id: str) -> dict[Identity, Camera]:
    """The project's cameras made from EXIF, by their EXIF identity."""
    out: dict[Identity, Camera] = {}
    for cam in s.scalars(select(Camera).where(Camera.project_id == project_id).order_by(Camera.id)):
        try:
            ident = identity_of_calibration(CameraCalibration.from_dict(cam.body))
        except CalibrationError:
            continue
        if ident is not None:
            out.setdefault(ident, cam)
    return out


def free_name(s: Session, project_id: str, name: str, taken: set[str]) -> str:
    """``name``, or ``name (2)``, ... when a camera of the project has it already."""
    used = taken | set(s.scalars(select(Camera.name).where(Camera.project_id == project_id)))
    out, n = name, 1
    while out in used:
        n += 1
        out = f"{name[:190]} ({n})"
    return out


def exif_calibration(
    image: str, info: ImageInfo, name: str | None = None, *, upload: bool = False
) -> CameraCalibration:
    try:
        return camera_from_exif(
            info.exif, image=image, size=(info.width, info.height), name=name
        ).calibration
    except ExifError as exc:
        if upload:
            raise InvalidInput(
                f"{exc}, and upload the image with its camera_id",
                loc=["body", "files", image, exc.tag],
            ) from exc
        raise InvalidInput(str(exc), loc=["body", "image", exc.tag]) from exc


def camera_from_image(
    s: Session,
    storage: Storage,
    project_id: str,
    *,
    image_id: str | None = None,
    image_name: str | None = None,
    name: str | None = None,
) -> tuple[Camera, bool]:
    """A digital camera from the EXIF of an image of the project (API.md "Cameras"; module
    :mod:`service.formats.exif`). An approximate camera of the project with the same EXIF
    identity (make, model, serial, focal length, image size) is returned instead of a new
    one; the flag says whether the camera was created."""
    get_project(s, project_id)
    if (image_id is None) == (image_name is None):
        raise InvalidInput("give image_id or image (its name), not both", loc=["body"])
    if image_id is not None:
        img = s.get(Image, image_id)
        if img is None or img.project_id != project_id:
            raise NotFound(f"image {image_id!r} not found in this project")
    else:
        img = s.scalar(
            select(Image).where(Image.project_id == project_id, Image.name == image_name)
        )
        if img is None:
            raise NotFound(f"image {image_name!r} not found in this project")
    try:
        exif = image_exif(storage.path(img.path))
    except OSError as exc:
        raise NotFound(f"image {img.name!r}: its file cannot be read ({exc})") from exc
    info = ImageInfo("", "", img.width, img.height, exif)
    calib = exif_calibration(img.name, info, name)
    if name is not None:
        return _add_camera(s, project_id, calib), True
    ident = identity_of_calibration(calib)
    for attempt in range(_FROM_IMAGE_ATTEMPTS):
        same = None if ident is None else exif_cameras(s, project_id).get(ident)
        if same is not None:
            return same, False
        named = dataclasses.replace(calib, name=free_name(s, project_id, calib.name, set()))
        try:
            return _add_camera(s, project_id, named), True
        except Conflict:
            # Another request took the free name at the same moment, most likely for the
            # camera of this very EXIF identity: look again (in a fresh transaction), and
            # answer that camera, or take the next free name.
            s.rollback()
            if attempt + 1 == _FROM_IMAGE_ATTEMPTS:
                raise
    raise AssertionError("unreachable")  # pragma: no cover


def create_camera(s: Session, project_id: str, body: dict[str, Any]) -> Camera:
    return _add_camera(s, project_id, _calibration(body))


def import_camera(s: Session, project_id: str, text: str, name: str | None) -> Camera:
    try:
        calib = read_protocol_text(text=text, name=name)
    except CalibrationError as exc:
        raise InvalidInput(f"protocol: {exc}", loc=["body", *exc.field.split(".")]) from exc
    return _add_camera(s, project_id, calib)


def get_camera(s: Session, project_id: str, camera_id: str) -> Camera:
    return get_row(s, Camera, "camera", camera_id, project_id)


def list_cameras(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Camera]:
    get_project(s, project_id)
    return page(s, Camera, [Camera.project_id == project_id], limit, cursor)


def delete_camera(s: Session, project_id: str, camera_id: str) -> None:
    cam = get_camera(s, project_id, camera_id)
    n = s.scalar(select(func.count()).select_from(Image).where(Image.camera_id == cam.id)) or 0
    if n:
        raise Conflict(f"camera {cam.name!r} is used by {n} image(s): delete them first")
    name = cam.name
    s.delete(cam)
    commit_or_conflict(s, f"camera {name!r} is used by an image added meanwhile: delete it first")
