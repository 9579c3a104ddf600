"""Every query and write of the service, one function each (routes and workers call these;
no SQL elsewhere). Each function takes a :class:`~sqlalchemy.orm.Session`, checks what it is
given, and raises the errors of :mod:`service.errors` naming the field, line or point; a
function that writes commits once at its end, so a rejected request changes nothing.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from sqlalchemy import ColumnElement, delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.crs import CRSError, ProjectCRS
from service.formats.exif import (
    ExifError,
    Identity,
    camera_body_defaults,
    camera_from_exif,
    exif_identity,
    identity_of_calibration,
)
from service.formats.protocol_text import read_protocol_text
from service.formats.tables import (
    ImageObservation,
    PointRecord,
    TableError,
    point_problem,
    read_observations_csv,
    read_points_csv,
)
from service.photogrammetry.calibration import CalibrationError, CameraCalibration

from .datum import datum_of, datum_refusal
from .db.models import (
    ApiKey,
    Camera,
    Image,
    Job,
    Observation,
    Point,
    Project,
    Result,
    ResultExterior,
    ResultPoint,
    Worker,
)
from .errors import Conflict, InvalidInput, NotFound, Unauthorized
from .ids import is_id, new_id, utcnow
from .jobs import partial_report
from .storage import ImageInfo, Storage, Upload, check_image_name, image_exif, inspect_image

T = TypeVar("T")

MAX_LIMIT = 1000
ACTIVE = ("queued", "running")


# ----------------------------------------------------------------------------- paging


@dataclass(frozen=True)
class Page(Generic[T]):
    items: list[T]
    next_cursor: str | None


def _page(
    s: Session, model: Any, where: Sequence[ColumnElement[bool]], limit: int, cursor: str | None
) -> Page[Any]:
    """Rows ordered by id (ULIDs: creation order); the cursor is the last id returned."""
    if not 1 <= limit <= MAX_LIMIT:
        raise InvalidInput(f"limit: must be 1 to {MAX_LIMIT}, got {limit}", loc=["query", "limit"])
    q = select(model).where(*where)
    if cursor is not None:
        if not is_id(cursor):
            raise InvalidInput(
                f"cursor: not a cursor of this list: {cursor!r}", loc=["query", "cursor"]
            )
        q = q.where(model.id > cursor)
    rows = list(s.scalars(q.order_by(model.id).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    return Page(rows, rows[-1].id if more and rows else None)


def _get(s: Session, model: type[T], kind: str, id_: str, project_id: str | None = None) -> T:
    row = s.get(model, id_)
    if row is None or (project_id is not None and row.project_id != project_id):  # type: ignore[attr-defined]
        raise NotFound(f"{kind} {id_!r} not found")
    return row


def _finite(value: float, loc: list[str | int]) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInput(f"{'.'.join(map(str, loc))}: must be a finite number", loc=loc)
    return float(value)


# ----------------------------------------------------------------------------- API keys


def key_digest(key: str) -> str:
    """The stored form of a key (SHA-256 hex)."""
    return _hash_key(key)


def _hash_key(key: str) -> str:
    # Keys are 256 random bits, so one SHA-256 is as strong as a slow password hash here.
    return hashlib.sha256(key.encode()).hexdigest()


def create_api_key(s: Session, name: str) -> tuple[ApiKey, str]:
    """A new key: the row and the key itself (shown once; only its hash is kept)."""
    if not name.strip():
        raise InvalidInput("name: must not be empty", loc=["name"])
    key = "atk_" + secrets.token_urlsafe(32)
    row = ApiKey(
        id=new_id(),
        name=name.strip(),
        prefix=key[:12],
        key_hash=_hash_key(key),
        created_at=utcnow(),
    )
    s.add(row)
    s.commit()
    return row, key


def list_api_keys(s: Session) -> list[ApiKey]:
    return list(s.scalars(select(ApiKey).order_by(ApiKey.id)))


def revoke_api_key(s: Session, key_id_or_name: str) -> int:
    """Revoke keys by id, prefix or name; the number revoked (0: none matched)."""
    rows = list(
        s.scalars(
            select(ApiKey).where(
                (ApiKey.id == key_id_or_name)
                | (ApiKey.name == key_id_or_name)
                | (ApiKey.prefix == key_id_or_name),
                ApiKey.revoked_at.is_(None),
            )
        )
    )
    for r in rows:
        r.revoked_at = utcnow()
    s.commit()
    return len(rows)


def active_key_count(s: Session) -> int:
    return (
        s.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.revoked_at.is_(None))) or 0
    )


def authenticate(s: Session, key: str | None) -> ApiKey:
    if not key:
        raise Unauthorized("no API key: send 'Authorization: Bearer <key>'")
    row = s.scalar(select(ApiKey).where(ApiKey.key_hash == _hash_key(key)))
    if row is None or row.revoked_at is not None:
        raise Unauthorized("the API key is unknown or revoked")
    return row


# ----------------------------------------------------------------------------- projects


def _check_crs(horizontal: str, vertical: str, allow_ballpark: bool) -> None:
    try:
        ProjectCRS.create(
            horizontal=horizontal, vertical=vertical, allow_ballpark_vertical=allow_ballpark
        )
    except CRSError as exc:
        text = str(exc)
        field = "vertical" if "vertical" in text.split(":")[0] else "horizontal"
        raise InvalidInput(text, loc=["body", "crs", field]) from exc


def create_project(
    s: Session,
    *,
    name: str,
    horizontal: str,
    vertical: str,
    angle_unit: str,
    allow_ballpark_vertical: bool,
) -> Project:
    _check_crs(horizontal, vertical, allow_ballpark_vertical)
    if s.scalar(select(Project.id).where(Project.name == name)):
        raise Conflict(f"a project named {name!r} exists already")
    row = Project(
        id=new_id(),
        name=name,
        crs_horizontal=horizontal,
        crs_vertical=vertical,
        angle_unit=angle_unit,
        allow_ballpark_vertical=allow_ballpark_vertical,
        created_at=utcnow(),
    )
    s.add(row)
    _commit(s, f"a project named {name!r} exists already")
    return row


def _commit(s: Session, conflict: str) -> None:
    try:
        s.commit()
    except IntegrityError as exc:
        s.rollback()
        raise Conflict(conflict) from exc


def get_project(s: Session, project_id: str) -> Project:
    return _get(s, Project, "project", project_id)


def list_projects(s: Session, *, limit: int, cursor: str | None) -> Page[Project]:
    return _page(s, Project, [], limit, cursor)


def update_project(s: Session, project_id: str, changes: dict[str, Any]) -> Project:
    p = get_project(s, project_id)
    busy = any(s.scalars(select(Job.id).where(Job.project_id == p.id, Job.status.in_(ACTIVE))))
    if busy and set(changes) - {"name"}:
        raise Conflict("the project has a queued or running job: only its name can change")
    h = changes.get("crs", {}).get("horizontal", p.crs_horizontal)
    v = changes.get("crs", {}).get("vertical", p.crs_vertical)
    ballpark = changes.get("allow_ballpark_vertical", p.allow_ballpark_vertical)
    if "crs" in changes or "allow_ballpark_vertical" in changes:
        _check_crs(h, v, ballpark)
    if "name" in changes and changes["name"] != p.name:
        if s.scalar(select(Project.id).where(Project.name == changes["name"])):
            raise Conflict(f"a project named {changes['name']!r} exists already")
        p.name = changes["name"]
    p.crs_horizontal, p.crs_vertical, p.allow_ballpark_vertical = h, v, ballpark
    if "angle_unit" in changes:
        p.angle_unit = changes["angle_unit"]
    _commit(s, "the project changed concurrently")
    return p


def delete_project(s: Session, storage: Storage, project_id: str) -> None:
    p = get_project(s, project_id)
    if s.scalar(select(Job.id).where(Job.project_id == p.id, Job.status == "running")):
        raise Conflict("the project has a running job: cancel it first")
    s.delete(p)
    s.commit()
    storage.delete_tree(storage.project_rel(project_id))


def project_counts(s: Session, project_id: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for key, model in (
        ("cameras", Camera),
        ("images", Image),
        ("points", Point),
        ("observations", Observation),
        ("jobs", Job),
    ):
        out[key] = (
            s.scalar(select(func.count()).select_from(model).where(model.project_id == project_id))
            or 0
        )
    return out


# ----------------------------------------------------------------------------- cameras


def _calibration(body: dict[str, Any]) -> CameraCalibration:
    try:
        return CameraCalibration.from_dict(camera_body_defaults(body))
    except CalibrationError as exc:
        raise InvalidInput(str(exc), loc=["body", *exc.field.split(".")]) from exc


def _camera_row(project_id: str, calib: CameraCalibration) -> Camera:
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
    row = _camera_row(project_id, calib)
    s.add(row)
    _commit(s, f"a camera named {calib.name!r} exists already in this project")
    return row


def _exif_cameras(s: Session, project_id: str) -> dict[Identity, Camera]:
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


def _free_name(s: Session, project_id: str, name: str, taken: set[str]) -> str:
    """``name``, or ``name (2)``, ... when a camera of the project has it already."""
    used = taken | set(s.scalars(select(Camera.name).where(Camera.project_id == project_id)))
    out, n = name, 1
    while out in used:
        n += 1
        out = f"{name[:190]} ({n})"
    return out


def _exif_calibration(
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
    calib = _exif_calibration(img.name, info, name)
    if name is None:
        ident = identity_of_calibration(calib)
        same = None if ident is None else _exif_cameras(s, project_id).get(ident)
        if same is not None:
            return same, False
        calib = dataclasses.replace(calib, name=_free_name(s, project_id, calib.name, set()))
    return _add_camera(s, project_id, calib), True


def create_camera(s: Session, project_id: str, body: dict[str, Any]) -> Camera:
    return _add_camera(s, project_id, _calibration(body))


def import_camera(s: Session, project_id: str, text: str, name: str | None) -> Camera:
    try:
        calib = read_protocol_text(text=text, name=name)
    except CalibrationError as exc:
        raise InvalidInput(f"protocol: {exc}", loc=["body", *exc.field.split(".")]) from exc
    return _add_camera(s, project_id, calib)


def camera_calibration(camera: Camera) -> CameraCalibration:
    return CameraCalibration.from_dict(camera.body)


def get_camera(s: Session, project_id: str, camera_id: str) -> Camera:
    return _get(s, Camera, "camera", camera_id, project_id)


def list_cameras(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Camera]:
    get_project(s, project_id)
    return _page(s, Camera, [Camera.project_id == project_id], limit, cursor)


def delete_camera(s: Session, project_id: str, camera_id: str) -> None:
    cam = get_camera(s, project_id, camera_id)
    n = s.scalar(select(func.count()).select_from(Image).where(Image.camera_id == cam.id)) or 0
    if n:
        raise Conflict(f"camera {cam.name!r} is used by {n} image(s): delete them first")
    name = cam.name
    s.delete(cam)
    _commit(s, f"camera {name!r} is used by an image added meanwhile: delete it first")


# ----------------------------------------------------------------------------- images


#: Tries of an upload whose new EXIF cameras another request made at the same moment.
_EXIF_CAMERA_ATTEMPTS = 3


def add_images(
    s: Session, storage: Storage, project_id: str, camera_id: str | None, uploads: list[Upload]
) -> list[Image]:
    """Check and keep uploaded images, all or none: names unique, each decoded once.

    Without ``camera_id`` each image's camera comes from its EXIF (:func:`camera_from_image`'s
    rules): images of one EXIF identity share a camera, an approximate camera of the project
    with that identity is reused, and the new cameras are kept with the images (or not at
    all). An image without usable EXIF is refused, naming the image and the missing tag."""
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
        infos = [inspect_image(u.path, name=u.name, exif=cam is None) for u in uploads]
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
                _commit(s, "an image or camera of that name was added concurrently")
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
    known = _exif_cameras(s, project_id)
    new: list[Camera] = []
    taken: set[str] = set()
    out: list[Camera] = []
    for u, info in zip(uploads, infos, strict=True):
        calib = _exif_calibration(u.name, info, upload=True)
        ident = exif_identity(info.exif, (info.width, info.height))
        cam = known.get(ident)
        if cam is None:
            name = _free_name(s, project_id, calib.name, taken)
            taken.add(name)
            cam = _camera_row(project_id, dataclasses.replace(calib, name=name))
            known[ident] = cam
            new.append(cam)
        out.append(cam)
    return out, new


def get_image(s: Session, project_id: str, image_id: str) -> Image:
    return _get(s, Image, "image", image_id, project_id)


def list_images(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Image]:
    get_project(s, project_id)
    return _page(s, Image, [Image.project_id == project_id], limit, cursor)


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
        col, row = (_finite(v, loc) for v in xy)
        if not (0 <= col <= img.width and 0 <= row <= img.height):
            raise InvalidInput(
                f"marks.{mark}: ({col}, {row}) is outside the image of "
                f"{img.width} x {img.height} px",
                loc=loc,
            )
        out[mark] = [col, row]
    img.fiducials = out
    s.commit()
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
    s.commit()
    return img


# ----------------------------------------------------------------------------- points


def _at(source: str, index: int, line: int | None) -> str:
    """Where an item is: ``points CSV line 4`` for a file, ``items[2]`` for a JSON body."""
    return f"{source} line {line}" if line is not None else f"{source}[{index}]"


def _point_check(i: int, p: PointRecord, where: str) -> None:
    if p.role not in ("control", "check"):
        raise InvalidInput(
            f"{where}: role must be control or check", loc=["body", "items", i, "role"]
        )
    if p.components not in ("xyz", "xy", "z"):
        raise InvalidInput(
            f"{where}: components must be xyz, xy or z", loc=["body", "items", i, "components"]
        )
    bad = point_problem(p)
    if bad is not None:
        raise InvalidInput(f"{where}: {bad[0]}: {bad[1]}", loc=["body", "items", i, bad[0]])


def upsert_points(
    s: Session,
    project_id: str,
    points: Sequence[PointRecord],
    source: str = "items",
    *,
    commit: bool = True,
) -> list[Point]:
    get_project(s, project_id)
    if not points:
        raise InvalidInput(f"{source}: no points given", loc=["body", "items"])
    seen: set[str] = set()
    for i, p in enumerate(points):
        where = f"{_at(source, i, p.line)} (point {p.name!r})"
        if not p.name or len(p.name) > 200:
            raise InvalidInput(
                f"{where}: name must be 1 to 200 characters", loc=["body", "items", i, "name"]
            )
        if p.name in seen:
            raise InvalidInput(
                f"{where}: point {p.name!r} is given twice", loc=["body", "items", i, "name"]
            )
        seen.add(p.name)
        _point_check(i, p, where)
    existing = {
        r.name: r
        for r in s.scalars(
            select(Point).where(Point.project_id == project_id, Point.name.in_(seen))
        )
    }
    rows = []
    for p in points:
        row = existing.get(p.name) or Point(
            id=new_id(), project_id=project_id, name=p.name, created_at=utcnow()
        )
        row.role, row.X, row.Y, row.Z = p.role, p.X, p.Y, p.Z
        row.components, row.sigma_xy_m, row.sigma_z_m = p.components, p.sigma_xy_m, p.sigma_z_m
        s.add(row)
        rows.append(row)
    if commit:
        _commit(s, "a point was added concurrently")
    else:
        s.flush()
    return rows


def points_from_csv(text: str) -> list[PointRecord]:
    try:
        return read_points_csv(text=text, source="points CSV")
    except TableError as exc:
        raise InvalidInput(str(exc), loc=["body", f"line {exc.line}"]) from exc


def list_points(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Point]:
    get_project(s, project_id)
    return _page(s, Point, [Point.project_id == project_id], limit, cursor)


def delete_point(s: Session, project_id: str, point_id: str) -> None:
    s.delete(_get(s, Point, "point", point_id, project_id))
    s.commit()


def upsert_observations(
    s: Session, project_id: str, items: Sequence[ImageObservation], source: str = "items"
) -> list[Observation]:
    get_project(s, project_id)
    if not items:
        raise InvalidInput(f"{source}: no observations given", loc=["body", "items"])
    images = {r.name: r for r in s.scalars(select(Image).where(Image.project_id == project_id))}
    points = {r.name: r for r in s.scalars(select(Point).where(Point.project_id == project_id))}
    seen: set[tuple[str, str]] = set()
    for i, o in enumerate(items):
        where = f"{_at(source, i, o.line)} (image {o.image!r}, point {o.point!r})"
        loc: list[str | int] = ["body", "items", i]
        img = images.get(o.image)
        if img is None:
            raise InvalidInput(f"{where}: no image {o.image!r} in the project", loc=[*loc, "image"])
        if o.point not in points:
            raise InvalidInput(
                f"{where}: no point {o.point!r} in the project (add the points first)",
                loc=[*loc, "point"],
            )
        col, row = _finite(o.col, [*loc, "col"]), _finite(o.row, [*loc, "row"])
        if not (0 <= col <= img.width and 0 <= row <= img.height):
            raise InvalidInput(
                f"{where}: ({col}, {row}) is outside the image of {img.width} x {img.height} px",
                loc=[*loc, "col"],
            )
        if not (math.isfinite(o.sigma_px) and o.sigma_px > 0):
            raise InvalidInput(f"{where}: sigma_px must be > 0", loc=[*loc, "sigma_px"])
        if (o.image, o.point) in seen:
            raise InvalidInput(f"{where}: measured twice in this request", loc=loc)
        seen.add((o.image, o.point))
    existing = {
        (r.image_id, r.point_id): r
        for r in s.scalars(select(Observation).where(Observation.project_id == project_id))
    }
    obs_rows: list[Observation] = []
    for o in items:
        key = (images[o.image].id, points[o.point].id)
        ob = existing.get(key) or Observation(
            id=new_id(),
            project_id=project_id,
            image_id=key[0],
            point_id=key[1],
            created_at=utcnow(),
        )
        ob.col, ob.row, ob.sigma_px = o.col, o.row, o.sigma_px
        s.add(ob)
        obs_rows.append(ob)
    _commit(s, "an observation was added concurrently")
    return obs_rows


def observations_from_csv(text: str) -> list[ImageObservation]:
    try:
        return read_observations_csv(text=text, source="observations CSV")
    except TableError as exc:
        raise InvalidInput(str(exc), loc=["body", f"line {exc.line}"]) from exc


def list_observations(
    s: Session, project_id: str, *, limit: int, cursor: str | None
) -> Page[Observation]:
    get_project(s, project_id)
    return _page(s, Observation, [Observation.project_id == project_id], limit, cursor)


def delete_observation(s: Session, project_id: str, observation_id: str) -> None:
    s.delete(_get(s, Observation, "observation", observation_id, project_id))
    s.commit()


def names_of(s: Session, ids: Iterable[str], model: Any) -> dict[str, str]:
    ids = list(set(ids))
    if not ids:
        return {}
    return dict(s.execute(select(model.id, model.name).where(model.id.in_(ids))).all())


# ----------------------------------------------------------------------------- jobs


def create_job(
    s: Session,
    storage: Storage,
    project_id: str,
    options: dict[str, Any],
    idempotency_key: str | None,
    max_attempts: int,
) -> tuple[Job, bool]:
    """Queue a job; with an Idempotency-Key already used in this project, the job made then
    (and False: not new). The project must have images and enough control or GNSS."""
    p = get_project(s, project_id)
    if idempotency_key is not None:
        old = s.scalar(
            select(Job).where(Job.project_id == p.id, Job.idempotency_key == idempotency_key)
        )
        if old is not None:
            if old.options != options:
                raise Conflict("Idempotency-Key: used before with other options")
            return old, False
    n_images = (
        s.scalar(select(func.count()).select_from(Image).where(Image.project_id == p.id)) or 0
    )
    if n_images < 2:
        raise InvalidInput(
            f"project {p.name!r} has {n_images} image(s): at least 2 needed",
            loc=["project", "images"],
        )
    control = s.scalars(
        select(Point)
        .where(Point.project_id == p.id, Point.role == "control")
        .where(Point.id.in_(select(Observation.point_id)))
        .order_by(Point.name)
    ).all()
    gnss = (
        s.scalar(
            select(func.count())
            .select_from(Image)
            .where(Image.project_id == p.id, Image.approximate.is_not(None))
        )
        or 0
    )
    verdict = datum_of(control, gnss)  # the datum rule, as at ingest and in absolute
    if verdict.source is None:
        raise InvalidInput(
            f"project {p.name!r}: {datum_refusal(verdict, 'measured')}",
            loc=["project", "points"],
        )
    job_id = new_id()
    job = Job(
        id=job_id,
        project_id=p.id,
        status="queued",
        options=options,
        idempotency_key=idempotency_key,
        created_at=utcnow(),
        timings={},
        workdir=storage.job_rel(p.id, job_id),
    )
    s.add(job)
    try:
        s.commit()
    except IntegrityError:
        s.rollback()
        old = s.scalar(
            select(Job).where(Job.project_id == p.id, Job.idempotency_key == idempotency_key)
        )
        if old is None:
            raise
        return old, False
    _ = max_attempts
    return job, True


def get_job(s: Session, job_id: str) -> Job:
    return _get(s, Job, "job", job_id)


def list_jobs(s: Session, project_id: str, *, limit: int, cursor: str | None) -> Page[Job]:
    get_project(s, project_id)
    return _page(s, Job, [Job.project_id == project_id], limit, cursor)


def cancel_job(s: Session, job_id: str) -> Job:
    """Cancel: a queued job ends at once; a running one is flagged and its worker stops it."""
    job = get_job(s, job_id)
    if job.status in ACTIVE:
        # Each write is conditional on the status it finds, not on the one read above: a
        # worker may claim the job (or its lease may run out) in between, and the cancel must
        # still land, as the end of a queued job or as the flag of a running one.
        done = s.execute(
            update(Job)
            .where(Job.id == job.id, Job.status == "queued")
            .values(
                status="canceled",
                cancel_requested=True,
                finished_at=utcnow(),
                error={"code": "canceled", "message": "canceled before it started", "stage": None},
            )
            .execution_options(synchronize_session=False)
        ).rowcount  # type: ignore[attr-defined]
        if not done:
            done = s.execute(
                update(Job)
                .where(Job.id == job.id, Job.status == "running")
                .values(cancel_requested=True)
                .execution_options(synchronize_session=False)
            ).rowcount  # type: ignore[attr-defined]
        s.commit()
        s.refresh(job)
        if done:
            return job
    raise Conflict(f"job {job.id} is {job.status}: only a queued or running job can be canceled")


def queue_depth(s: Session) -> dict[str, int]:
    rows = s.execute(
        select(Job.status, func.count()).where(Job.status.in_(ACTIVE)).group_by(Job.status)
    ).all()
    out = {"queued": 0, "running": 0}
    out.update({k: int(v) for k, v in rows})
    return out


def report_worker(
    s: Session, worker: str, *, versions: dict[str, str] | None = None, job_id: str | None = None
) -> None:
    """A worker says it lives (at start with its versions, then between jobs)."""
    now = utcnow()
    row = s.get(Worker, worker)
    if row is None:
        row = Worker(id=worker, started_at=now, last_seen_at=now, versions=versions or {})
        s.add(row)
    row.last_seen_at, row.job_id = now, job_id
    if versions is not None:
        row.versions = versions
    s.commit()


def workers_seen(s: Session) -> list[Worker]:
    """Workers by last report, newest first."""
    return list(s.scalars(select(Worker).order_by(Worker.last_seen_at.desc()).limit(100)))


# ----------------------------------------------------------------------------- results


def get_result(s: Session, job_id: str) -> tuple[Job, Result]:
    job = get_job(s, job_id)
    if job.status != "succeeded":
        raise Conflict(f"job {job.id} is {job.status}: results come with a succeeded job")
    res = s.get(Result, job.id)
    if res is None:  # pragma: no cover - written in the same transaction as the status
        raise NotFound(f"results of job {job.id} not found")
    return job, res


def get_partial_report(s: Session, job_id: str) -> dict[str, Any] | None:
    """The partial report of a failed or canceled job (service.jobs.partial_report), None for a
    succeeded one; a queued or running job is a conflict (it has no report yet)."""
    job = get_job(s, job_id)
    if job.status == "succeeded":
        return None
    if job.status in ("failed", "canceled"):
        return partial_report(job)
    raise Conflict(f"job {job.id} is {job.status}: its report comes when it has ended")


def result_exterior(s: Session, job_id: str) -> list[ResultExterior]:
    return list(
        s.scalars(
            select(ResultExterior)
            .where(ResultExterior.job_id == job_id)
            .order_by(ResultExterior.image)
        )
    )


def result_points(s: Session, job_id: str) -> list[ResultPoint]:
    return list(
        s.scalars(
            select(ResultPoint).where(ResultPoint.job_id == job_id).order_by(ResultPoint.name)
        )
    )


def delete_rows(s: Session, model: Any, **where: Any) -> None:
    s.execute(delete(model).filter_by(**where))


# ----------------------------------------------------------------------------- gcp_list.txt


def import_gcp_list(
    s: Session,
    project_id: str,
    text: str,
    *,
    sigma_xy_m: float | None = None,
    sigma_z_m: float | None = None,
    role: str | None = None,
) -> tuple[int, int, list[str]]:
    """Create control points and their measurements from an OpenDroneMap gcp_list.txt; the
    numbers of points and observations, and warnings. Coordinates in another CRS than the
    project's are transformed into it (horizontally; heights are kept).

    A file whose heights are all zero has none (ODM writes 0 for unknown heights): its new
    points are planimetric (components ``xy``, no Z) and the answer warns; a point already in
    the project keeps its height and components. ``sigma_xy_m``, ``sigma_z_m`` and ``role``
    apply to every point of the file (default: 0.02 m and control for a new point; a point
    already in the project keeps its own)."""
    from pyproj import CRS, Transformer
    from pyproj.exceptions import CRSError as ProjCRSError

    from service.formats.gcp_list import read_gcp_list

    p = get_project(s, project_id)
    try:
        gcp = read_gcp_list(text=text)
    except TableError as exc:
        raise InvalidInput(str(exc), loc=["body", f"line {exc.line}"]) from exc
    try:
        src = CRS.from_user_input(gcp.crs)
    except ProjCRSError as exc:
        raise InvalidInput(
            f"gcp_list.txt line 1: PROJ cannot read the CRS {gcp.crs!r}", loc=["body", "line 1"]
        ) from exc
    if src.is_geocentric:
        raise InvalidInput(
            f"gcp_list.txt line 1: the CRS {gcp.crs!r} is geocentric; give the points in a "
            "projected or geographic CRS",
            loc=["body", "line 1"],
        )
    for key, val in (("sigma_xy_m", sigma_xy_m), ("sigma_z_m", sigma_z_m)):
        if val is not None and not (math.isfinite(val) and 0 < val <= 1000):
            raise InvalidInput(f"{key}: must be > 0 and at most 1000 m", loc=["query", key])
    if role is not None and role not in ("control", "check"):
        raise InvalidInput("role: must be control or check", loc=["query", "role"])
    dst = CRS.from_user_input(p.crs_horizontal)
    warnings: list[str] = []
    no_heights = all(m.Z == 0.0 for m in gcp.measurements)
    if no_heights:
        warnings.append(
            "gcp_list.txt: every height is 0, i.e. the heights are unknown: the points are "
            "imported as planimetric control (components 'xy', no Z); give heights (or "
            "height points, components 'z') or GNSS positions of the images, otherwise the "
            "block's vertical datum is undetermined"
        )
    coords: dict[str, tuple[float, float, float, int]] = {}
    for m in gcp.measurements:
        old = coords.get(m.point)
        if old is not None and max(abs(old[0] - m.X), abs(old[1] - m.Y), abs(old[2] - m.Z)) > 1e-6:
            raise InvalidInput(
                f"gcp_list.txt line {m.line}: point {m.point!r} has other "
                f"coordinates than on line {old[3]}",
                loc=["body", f"line {m.line}"],
            )
        coords.setdefault(m.point, (m.X, m.Y, m.Z, m.line))
    names = list(coords)
    xyz = [coords[n][:3] for n in names]
    if not src.equals(dst, ignore_axis_order=False) and src.to_2d() != dst.to_2d():
        t = Transformer.from_crs(
            src.to_2d() if len(src.axis_info) > 2 else src, dst, always_xy=True
        )
        moved = []
        for x, y, z in xyz:
            e, n = t.transform(x, y)
            if not (math.isfinite(e) and math.isfinite(n)):
                raise InvalidInput(
                    f"gcp_list.txt: point ({x}, {y}) cannot be transformed from "
                    f"{gcp.crs} into {p.crs_horizontal}",
                    loc=["body"],
                )
            moved.append((float(e), float(n), z))
        xyz = moved
        warnings.append(
            f"coordinates transformed from {gcp.crs} into {p.crs_horizontal} "
            "(horizontal only: heights are used as given)"
        )
    # The file has no roles: a new point is a control point, one already in the project keeps
    # its role (a check point stays one), components and sigmas; its coordinates are the file's.
    known = {
        r.name: r
        for r in s.scalars(select(Point).where(Point.project_id == p.id, Point.name.in_(names)))
    }
    points = []
    for n, (x, y, z) in zip(names, xyz, strict=True):
        old_pt = known.get(n)
        sxy = sigma_xy_m or (
            old_pt.sigma_xy_m if old_pt is not None and old_pt.sigma_xy_m is not None else 0.02
        )
        sz = sigma_z_m or (
            old_pt.sigma_z_m if old_pt is not None and old_pt.sigma_z_m is not None else 0.02
        )
        new_role = role or (old_pt.role if old_pt is not None else "control")
        comps = old_pt.components if old_pt is not None else "xyz"
        zz: float | None = z
        if no_heights:
            zz = old_pt.Z if old_pt is not None else None
            comps = old_pt.components if old_pt is not None else "xy"
        points.append(
            PointRecord(n, new_role, x, y, zz, comps, sxy, sz)  # type: ignore[arg-type]
        )
    obs = [ImageObservation(m.image, m.point, m.col, m.row) for m in gcp.measurements]
    # Both in one transaction: check the observations against the points before writing.
    images = set(s.scalars(select(Image.name).where(Image.project_id == p.id)))
    for m in gcp.measurements:
        if m.image not in images:
            raise InvalidInput(
                f"gcp_list.txt line {m.line}: no image {m.image!r} in the "
                "project (upload the images first)",
                loc=["body", f"line {m.line}"],
            )
    try:  # one transaction: a rejected file changes nothing
        upsert_points(s, p.id, points, source="gcp_list.txt", commit=False)
        upsert_observations(s, p.id, obs, source="gcp_list.txt")
    except BaseException:
        s.rollback()
        raise
    return len(points), len(obs), warnings
