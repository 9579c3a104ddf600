"""/v1/projects"""

from __future__ import annotations

from fastapi import APIRouter, Response, status
from sqlalchemy.orm import Session

from service.db import Project
from service.repository import projects as repo

from ..deps import Cursor, Limit, SessionDep, SettingsDep, StorageDep
from ..schemas import Counts, CRSOut, Page, ProjectCreate, ProjectPublic, ProjectUpdate
from ._common import problems

router = APIRouter(prefix="/v1/projects", tags=["projects"])


def public(s: Session, p: Project) -> ProjectPublic:
    # A mapper, not the row through response_model: the counts are queries (a Session), and
    # the row holds the CRS as two columns where the answer nests them.
    return ProjectPublic(
        id=p.id,
        name=p.name,
        crs=CRSOut(horizontal=p.crs_horizontal, vertical=p.crs_vertical),
        angle_unit=p.angle_unit,
        allow_ballpark_vertical=p.allow_ballpark_vertical,
        created_at=p.created_at,
        counts=Counts(**repo.project_counts(s, p.id)),
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ProjectPublic,
    responses=problems(409, 422),
)
def create_project(
    body: ProjectCreate, s: SessionDep, settings: SettingsDep, response: Response
) -> ProjectPublic:
    """Create a project; an unknown or unusable CRS is 422, a name in use 409."""
    p = repo.create_project(
        s,
        name=body.name,
        horizontal=body.crs.horizontal,
        vertical=body.crs.vertical,
        angle_unit=body.angle_unit,
        allow_ballpark_vertical=body.allow_ballpark_vertical,
        proj_data_dir=settings.proj_data_dir,
    )
    response.headers["Location"] = f"/v1/projects/{p.id}"
    return public(s, p)


@router.get("", response_model=Page[ProjectPublic], responses=problems(422))
def list_projects(s: SessionDep, limit: Limit = 100, cursor: Cursor = None) -> Page[ProjectPublic]:
    page = repo.list_projects(s, limit=limit, cursor=cursor)
    return Page(items=[public(s, p) for p in page.items], next_cursor=page.next_cursor)


@router.get("/{project_id}", response_model=ProjectPublic, responses=problems(404))
def get_project(project_id: str, s: SessionDep) -> ProjectPublic:
    return public(s, repo.get_project(s, project_id))


@router.patch("/{project_id}", response_model=ProjectPublic, responses=problems(404, 409, 422))
def update_project(
    project_id: str, body: ProjectUpdate, s: SessionDep, settings: SettingsDep
) -> ProjectPublic:
    """Change the name, CRS, angle unit or the ballpark switch (not while a job runs)."""
    changes = body.model_dump(exclude_unset=True)
    for key in ("name", "angle_unit", "allow_ballpark_vertical", "crs"):
        if key in changes and changes[key] is None:
            del changes[key]
    return public(s, repo.update_project(s, project_id, changes, settings.proj_data_dir))


@router.delete(
    "/{project_id}", status_code=status.HTTP_204_NO_CONTENT, responses=problems(404, 409)
)
def delete_project(project_id: str, s: SessionDep, storage: StorageDep) -> Response:
    """Delete a project with its images, points, jobs and results (409 while a job runs)."""
    repo.delete_project(s, storage, project_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
