"""Projects (API.md "Projects"): create, read, change, delete, and their counts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.crs import CRSError, ProjectCRS
from service.db.models import Camera, Image, Job, Observation, Point, Project
from service.errors import Conflict, InvalidInput
from service.ids import new_id, utcnow
from service.repository.common import ACTIVE, Page, commit_or_conflict, get_row, page
from service.storage import Storage


def _check_crs(
    horizontal: str, vertical: str, allow_ballpark: bool, proj_data_dir: Path | None
) -> None:
    try:
        ProjectCRS.create(
            horizontal=horizontal,
            vertical=vertical,
            allow_ballpark_vertical=allow_ballpark,
            proj_data_dir=proj_data_dir,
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
    proj_data_dir: Path | None = None,
) -> Project:
    _check_crs(horizontal, vertical, allow_ballpark_vertical, proj_data_dir)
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
    commit_or_conflict(s, f"a project named {name!r} exists already")
    return row


def get_project(s: Session, project_id: str) -> Project:
    return get_row(s, Project, "project", project_id)


def list_projects(s: Session, *, limit: int, cursor: str | None) -> Page[Project]:
    return page(s, Project, [], limit, cursor)


def update_project(
    s: Session, project_id: str, changes: dict[str, Any], proj_data_dir: Path | None = None
) -> Project:
    p = get_project(s, project_id)
    busy = any(s.scalars(select(Job.id).where(Job.project_id == p.id, Job.status.in_(ACTIVE))))
    if busy and set(changes) - {"name"}:
        raise Conflict("the project has a queued or running job: only its name can change")
    h = changes.get("crs", {}).get("horizontal", p.crs_horizontal)
    v = changes.get("crs", {}).get("vertical", p.crs_vertical)
    ballpark = changes.get("allow_ballpark_vertical", p.allow_ballpark_vertical)
    if "crs" in changes or "allow_ballpark_vertical" in changes:
        _check_crs(h, v, ballpark, proj_data_dir)
    if "name" in changes and changes["name"] != p.name:
        if s.scalar(select(Project.id).where(Project.name == changes["name"])):
            raise Conflict(f"a project named {changes['name']!r} exists already")
        p.name = changes["name"]
    p.crs_horizontal, p.crs_vertical, p.allow_ballpark_vertical = h, v, ballpark
    if "angle_unit" in changes:
        p.angle_unit = changes["angle_unit"]
    commit_or_conflict(s, "the project changed concurrently")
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
