"""Images (API.md "Images"): the upload (all or nothing, cameras from EXIF when none is
named), read, list, delete, measured fiducials and the approximate orientation."""

from __future__ import annotations

import dataclasses
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db.models import Camera, Image
from service.defaults import MAX_IMAGE_PIXELS
from service.errors import Conflict, InvalidInput
from service.formats.exif import exif_identity
from service.ids import new_id, utcnow
from service.repository.cameras import camera_row, exif_calibration, exif_cameras, free_name
from service.repository.common import (
    Page,
    commit_or_conflict,
    commit_or_gone,
    finite,
    get_row,
    page,
)
from service.repository.projects import get_project
from service.storage import ImageInfo, Storage, Upload, check_image_name, inspect_image

#: Tries of an upload whose new EXIF cameras another request made at the same moment.
_EXIF_CAMERA_ATTEMPTS = 3


def add_images(
    s: Session,
    storage: Storage,
    project_id: str,
    camera_id: str | None,
    uploads: list[Upload],
    *,
    max_pixels: int = MAX_IMAGE_PIXELS,
) -> list[Image]:
    """Check and keep uploaded images, all or none: names unique, each judged by its header
    (at most ``max_pixels``) and decoded once (:func:`service.storage.inspect_image`).

    Without ``camera_id`` each image's camera comes from its EXIF (the rules of
    :func:`service.repository.cameras.camera_from_image`): images of one EXIF identity share a
    camera, an approximate camera of the project with that identity is reused, and the new
    cameras are kept with the images (or not at all). An image without usable EXIF is refused,
    naming the image and the missing tag."""
    new_cameras: list[Camera] = []
    try:
        get_project(s, project_id)
        cam: Camera | None = None
        if camera_id:
            cam = s.get(Camera, camera_id)
            if cam is None or cam.project_id != project_id:
                raise InvalidInput(
                    f"camera_id: no camera {camera_id!r} in this project",
                    loc=["body", "camera_id"],
                )
        if not uploads:
            raise InvalidInput("files: no file parts named 'files'", loc=["body", "files"])
        seen: set[str] = set()
        for u in uploads:
            check_image_name(u.name, loc=["body", "files", u.name])
            if u.name in seen:
                raise Conflict(f"image {u.name!r} is given twice in this request")
            seen.add(u.name)
        taken = set(
            s.scalars(
                select(Image.name).where(Image.project_id == project_id, Image.name.in_(seen))
            )
        )
        if taken:
            raise Conflict(f"image(s) already in the project: {', '.join(sorted(taken))}")
        infos = [
            inspect_image(u.path, name=u.name, exif=cam is None, max_pixels=max_pixels)
            for u in uploads
        ]
        if cam is not None:
            cams = [cam] * len(uploads)
            sensor = cam.body.get("sensor_px")
            if cam.kind == "digital" and sensor:
                for u, info in zip(uploads, infos, strict=True):
                    if (info.width, info.height) != tuple(sensor):
                        raise InvalidInput(
                            f"{u.name}: {info.width} x {info.height} px, but camera "
                            f"{cam.name!r} has a sensor of {sensor[0]} x {sensor[1]} px",
                            loc=["body", "files", u.name],
                        )
        else:
            cams, new_cameras = _cameras_from_exif(s, project_id, uploads, infos)
    except BaseException:
        for u in uploads:
            u.abort()
        raise
    rows: list[Image] = []
    committed: list[str] = []
    try:
        ids = [new_id() for _ in uploads]
        for u, info, image_id in zip(uploads, infos, ids, strict=True):
            rel = storage.image_rel(project_id, image_id, info.suffix)
            storage.commit(u, rel)
            committed.append(rel)
        for attempt in range(_EXIF_CAMERA_ATTEMPTS):
            rows = [
                Image(
                    id=image_id,
                    project_id=project_id,
                    camera_id=c.id,
                    name=u.name,
                    width=info.width,
                    height=info.height,
                    bytes=u.bytes,
                    sha256=u.sha256,
                    path=rel,
                    created_at=utcnow(),
                )
                for u, info, c, image_id, rel in zip(
                    uploads, infos, cams, ids, committed, strict=True
                )
            ]
            try:
                s.add_all(new_cameras)
                s.flush()
                s.add_all(rows)
                commit_or_conflict(s, "an image or camera of that name was added concurrently")
                break
            except (IntegrityError, Conflict):
                s.rollback()
                # Another request made the camera of the same EXIF identity at the same
                # moment: take the one it made (the rules of _cameras_from_exif) and try
                # again. A clash of image names stays a conflict.
                if cam is not None or not new_cameras or attempt + 1 == _EXIF_CAMERA_ATTEMPTS:
                    raise Conflict(
                        "an image or camera of that name was added concurrently"
                    ) from None
                taken = set(
                    s.scalars(
                        select(Image.name).where(
                            Image.project_id == project_id, Image.name.in_(seen)
                        )
                    )
                )
                if taken:
                    raise Conflict(
                        f"image(s) already in the project: {', '.join(sorted(taken))}"
                    ) from None
                cams, new_cameras = _cameras_from_exif(s, project_id, uploads, infos)
    except BaseException:
        for rel in committed:
            storage.delete(rel)
        for u in uploads:
            u.abort()
        raise
    return rows


def _cameras_from_exif(
    s: Session, project_id: str, uploads: list[Upload], infos: list[ImageInfo]
) -> tuple[list[Camera], list[Camera]]:
    """Each upload's camera from its EXIF (:func:`add_images`), and the cameras to add."""
    known = exif_cameras(s, project_id)
    new: list[Camera] = []
    taken: set[str] = set()
    out: list[Camera] = []
    for u, info in zip(uploads, infos, strict=True):
        calib = exif_calibration(u.name, info, upload=True)
        ident = exif_identity(info.exif, (info.width, info.height))
        cam = known.get(ident)
        if cam is None:
            name = free_name(s, project_id, calib.name, taken)
            taken.add(name)
            cam = camera_row(project_id, dataclasses.replace(calib, name=name))
            known[ident] = cam
            new.append(cam)
        out.append(cam)
    return out, new


def get_image(s: Session, project_id: str, image_id: str) -> Image:
    return get_row(s, Image, "image", image_id, project_id)


def list_images(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Image]:
    get_project(s, project_id)
    return page(s, Image, [Image.project_id == project_id], limit, cursor)


def delete_image(s: Session, storage: Storage, project_id: str, image_id: str) -> None:
    img = get_image(s, project_id, image_id)
    rel = img.path
    s.delete(img)
    s.commit()
    storage.delete(rel)


def set_fiducials(
    s: Session, project_id: str, image_id: str, marks: dict[str, list[float]]
) -> Image:
    img = get_image(s, project_id, image_id)
    cam = s.get(Camera, img.camera_id)
    assert cam is not None
    if cam.kind != "film":
        raise InvalidInput(
            f"image {img.name!r}: camera {cam.name!r} is digital, it has no fiducial marks",
            loc=["body", "marks"],
        )
    known = set(cam.body.get("fiducials_mm", {}))
    if not marks:
        raise InvalidInput("marks: give at least one mark", loc=["body", "marks"])
    out: dict[str, list[float]] = {}
    for mark, xy in marks.items():
        loc: list[str | int] = ["body", "marks", mark]
        if mark not in known:
            raise InvalidInput(
                f"marks.{mark}: camera {cam.name!r} has no fiducial {mark!r} "
                f"(it has {', '.join(sorted(known))})",
                loc=loc,
            )
        if len(xy) != 2:
            raise InvalidInput(
                f"marks.{mark}: expected [col, row], got {len(xy)} value(s)", loc=loc
            )
        col, row = (finite(v, loc) for v in xy)
        if not (0 <= col <= img.width and 0 <= row <= img.height):
            raise InvalidInput(
                f"marks.{mark}: ({col}, {row}) is outside the image of "
                f"{img.width} x {img.height} px",
                loc=loc,
            )
        out[mark] = [col, row]
    img.fiducials = out
    commit_or_gone(s, f"image {image_id!r} not found (deleted meanwhile)")
    return img


def set_approximate(s: Session, project_id: str, image_id: str, body: dict[str, Any]) -> Image:
    img = get_image(s, project_id, image_id)
    angles = [k for k in ("omega", "phi", "kappa") if body.get(k) is not None]
    if angles and len(angles) != 3:
        raise InvalidInput(
            "omega, phi, kappa: give all three angles or none", loc=["body", "omega"]
        )
    if angles and body.get("sigma_angle") is None:
        raise InvalidInput("sigma_angle: required with the angles", loc=["body", "sigma_angle"])
    for k in ("sigma_position_m", "sigma_angle"):
        if body.get(k) is not None and body[k] <= 0:
            raise InvalidInput(f"{k}: must be > 0", loc=["body", k])
    img.approximate = {k: v for k, v in body.items() if v is not None}
    commit_or_gone(s, f"image {image_id!r} not found (deleted meanwhile)")
    return img
