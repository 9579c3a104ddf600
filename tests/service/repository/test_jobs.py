"""Queueing a job with an Idempotency-Key (service.repository.jobs.create_job), against the
database itself, on SQLite and PostgreSQL: the same key and request answer the same job, the
same key with other options is 409 naming the key, whether the requests come one after the
other or at once (threads with sessions of their own, the race left to chance or made certain
as in test_points); a project deleted between the checks and the insert is 404, not a 500."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db import Database, Image, Job, Project
from service.errors import Conflict, NotFound
from service.ids import new_id, utcnow
from service.repository.cameras import create_camera
from service.repository.jobs import create_job
from service.repository.projects import create_project
from service.storage import Storage
from tests.lmk15 import CALIBRATION
from tests.service.repository.test_points import RACES, _at_once, _before_first_write

#: Clients at once.
N = 8
KEY = "run-2026-01"
HUBER = {"adjustment": {"robust": "huber"}}
CAUCHY = {"adjustment": {"robust": "cauchy"}}


def _block(database: Database) -> str:
    """A project a job can be queued for: 3 images with GNSS positions (the datum rule)."""
    with database.session() as s:
        p = create_project(
            s,
            name="p",
            horizontal="EPSG:25833",
            vertical="ellipsoidal",
            angle_unit="deg",
            allow_ballpark_vertical=False,
        )
        cam = create_camera(s, p.id, {**CALIBRATION.to_dict(), "name": "c"})
        for k in range(3):
            s.add(
                Image(
                    id=new_id(),
                    project_id=p.id,
                    camera_id=cam.id,
                    name=f"I{k}",
                    width=1000,
                    height=1000,
                    bytes=1,
                    sha256="0" * 64,
                    path=f"projects/{p.id}/images/I{k}",
                    created_at=utcnow(),
                    approximate={"X": 460000.0 + 100 * k, "Y": 5550000.0, "Z": 300.0},
                )
            )
        s.commit()
        return p.id


def _jobs(database: Database, pid: str) -> list[Job]:
    with database.session() as s:
        return list(s.scalars(select(Job).where(Job.project_id == pid)))


def test_the_same_key_one_after_the_other(database: Database, tmp_path: Path) -> None:
    pid = _block(database)
    storage = Storage(tmp_path)
    with database.session() as s:
        first, new = create_job(s, storage, pid, HUBER, KEY)
        assert new
    with database.session() as s:
        again, new = create_job(s, storage, pid, HUBER, KEY)
        assert (again.id, new) == (first.id, False)
    with database.session() as s, pytest.raises(Conflict, match=KEY):
        create_job(s, storage, pid, CAUCHY, KEY)
    with database.session() as s:
        other, new = create_job(s, storage, pid, HUBER, "another key")
        assert new
        assert other.id != first.id
    assert sorted(j.id for j in _jobs(database, pid)) == sorted([first.id, other.id])


@pytest.mark.parametrize("race", RACES)
@pytest.mark.parametrize("mixed", [False, True], ids=["same-options", "other-options"])
def test_the_same_key_at_once(database: Database, tmp_path: Path, mixed: bool, race: str) -> None:
    """All clients send one new key; with ``mixed``, every other one with other options. One
    job is made; each client with its options gets it (one of them as new), each other 409
    naming the key, the answer it would get one after the other."""
    pid = _block(database)
    storage = Storage(tmp_path)

    def options(i: int) -> dict[str, Any]:
        return CAUCHY if mixed and i % 2 else HUBER

    def work(i: int, s: Session) -> tuple[str, bool]:
        job, new = create_job(s, storage, pid, options(i), KEY)
        return job.id, new

    results = _at_once(database, N, work, aligned=race == "aligned")
    (job,) = _jobs(database, pid)
    assert job.idempotency_key == KEY
    answered = []
    for i, r in enumerate(results):
        if options(i) == job.options:
            assert not isinstance(r, BaseException), f"client {i}: {type(r).__name__}: {r}"
            assert r[0] == job.id
            answered.append(r[1])
        else:
            assert isinstance(r, Conflict), f"client {i}: {r!r}"
            assert KEY in r.detail
    assert sorted(answered) == [False] * (len(answered) - 1) + [True]
    assert len(answered) == (N // 2 if mixed else N)


@pytest.mark.parametrize("key", [KEY, None], ids=["key", "no-key"])
def test_a_project_deleted_meanwhile_is_not_found(
    database: Database, tmp_path: Path, key: str | None
) -> None:
    """The request reads the project, its images and control; another request deletes the
    project; the insert of the job is refused by its foreign key: 404 naming the project."""
    pid = _block(database)

    def delete_project() -> None:
        with database.session() as other:
            p = other.get(Project, pid)
            assert p is not None
            other.delete(p)
            other.commit()

    with (
        database.session() as s,
        _before_first_write(database, delete_project),
        pytest.raises(NotFound, match=pid),
    ):
        create_job(s, Storage(tmp_path), pid, HUBER, key)
    with database.session() as s:
        assert s.scalar(select(func.count()).select_from(Job)) == 0
