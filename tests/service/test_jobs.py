"""The jobs table as a queue (service.jobs): atomic claim, lease, requeue with an attempts limit,
cancel, release, and results written in one transaction; on SQLite and PostgreSQL."""

from __future__ import annotations

import threading
import time

import pytest
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from service import jobs
from service.db import Database, Job, Result, ResultExterior, ResultPoint
from service.ids import new_id, utcnow
from service.repository import jobs as repo
from service.repository.projects import create_project


def _project(db: Database) -> str:
    with db.session() as s:
        p = create_project(
            s,
            name=f"p{new_id()}",
            horizontal="EPSG:25833",
            vertical="ellipsoidal",
            angle_unit="deg",
            allow_ballpark_vertical=False,
        )
        return p.id


def _queue(db: Database, project_id: str, n: int) -> list[str]:
    ids = []
    with db.session() as s:
        for _ in range(n):
            jid = new_id()
            s.add(
                Job(
                    id=jid,
                    project_id=project_id,
                    status="queued",
                    options={},
                    created_at=utcnow(),
                    timings={},
                    workdir=f"projects/{project_id}/jobs/{jid}",
                )
            )
            ids.append(jid)
        s.commit()
    return ids


def _job(db: Database, job_id: str) -> Job:
    with db.session() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def test_claim_takes_the_oldest_and_each_job_once_under_concurrency(database: Database) -> None:
    pid = _project(database)
    ids = _queue(database, pid, 24)
    claimed: list[tuple[str, str]] = []
    lock = threading.Lock()

    def work(me: str) -> None:
        while True:
            with database.session() as s:
                job = jobs.claim(s, me, lease_seconds=60, max_attempts=3)
            if job is None:
                return
            with lock:
                claimed.append((job.id, me))

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    got = [j for j, _ in claimed]
    assert sorted(got) == sorted(ids)  # every job claimed ...
    assert len(set(got)) == len(got)  # ... exactly once
    with database.session() as s:
        rows = list(s.scalars(select(Job)))
    assert all(r.status == "running" and r.attempts == 1 and r.lease_owner for r in rows)
    assert {r.lease_owner for r in rows} == {w for _, w in claimed}


def test_claim_order_is_oldest_first(database: Database) -> None:
    pid = _project(database)
    ids = _queue(database, pid, 3)
    with database.session() as s:
        assert [
            jobs.claim(s, "w", lease_seconds=60, max_attempts=3).id  # type: ignore[union-attr]
            for _ in range(3)
        ] == ids
        assert jobs.claim(s, "w", lease_seconds=60, max_attempts=3) is None


def test_expired_lease_requeues_then_fails_after_the_attempts_limit(database: Database) -> None:
    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    for attempt in (1, 2):
        with database.session() as s:
            job = jobs.claim(s, f"w{attempt}", lease_seconds=0.05, max_attempts=2)
            assert job is not None
            assert job.id == jid
            assert job.attempts == attempt
            jobs.heartbeat(
                s, jid, f"w{attempt}", lease_seconds=0.05, stage="features", progress=0.3
            )
        time.sleep(0.1)
        with database.session() as s:
            assert jobs.requeue_expired(s, max_attempts=2) == 1
        job = _job(database, jid)
        if attempt == 1:
            assert job.status == "queued"
            assert job.lease_owner is None
            assert job.attempts == 1
    final = _job(database, jid)
    assert final.status == "failed"
    assert final.error is not None
    assert final.error["code"] == "lease_expired"
    assert final.error["stage"] == "features"
    assert "2 attempt" in final.error["message"]
    assert final.finished_at is not None


def test_heartbeat_keeps_the_lease_and_a_lost_lease_cannot_write(database: Database) -> None:
    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    with database.session() as s:
        jobs.claim(s, "old", lease_seconds=0.3, max_attempts=3)
    for _ in range(4):  # 0.4 s of heartbeats keeps a 0.3 s lease alive
        time.sleep(0.1)
        with database.session() as s:
            beat = jobs.heartbeat(
                s, jid, "old", lease_seconds=0.3, stage="sfm", progress=0.5, timings={"ingest": 0.1}
            )
            assert beat.owned
            assert not beat.cancel_requested
            assert jobs.requeue_expired(s, max_attempts=3) == 0
    job = _job(database, jid)
    assert (job.stage, job.progress, job.timings) == ("sfm", 0.5, {"ingest": 0.1})
    time.sleep(0.4)  # the old worker stops beating: the job goes to a new one
    with database.session() as s:
        new = jobs.claim(s, "new", lease_seconds=60, max_attempts=3)
        assert new is not None
        assert new.attempts == 2
        assert not jobs.heartbeat(s, jid, "old", lease_seconds=60).owned
        assert not jobs.fail(s, jid, "old", code="x", message="late", stage="sfm")
        assert not jobs.succeed(s, jid, "old", _results([]), {})
    job = _job(database, jid)
    assert job.status == "running"
    assert job.lease_owner == "new"
    assert job.error is None


def test_cancel_queued_running_and_finished(database: Database) -> None:
    pid = _project(database)
    a, b = _queue(database, pid, 2)
    with database.session() as s:
        assert repo.cancel_job(s, a).status == "canceled"
        job = jobs.claim(s, "w", lease_seconds=60, max_attempts=3)
        assert job is not None
        assert job.id == b
        running = repo.cancel_job(s, b)
        assert running.status == "running"
        assert running.cancel_requested
        assert jobs.heartbeat(s, b, "w", lease_seconds=60).cancel_requested
        assert jobs.mark_canceled(s, b, "w", stage="matching")
        from service.errors import Conflict

        with pytest.raises(Conflict, match="canceled"):
            repo.cancel_job(s, b)
    assert _job(database, b).error["stage"] == "matching"  # type: ignore[index]


def test_a_dead_workers_canceled_job_ends_canceled_not_requeued(database: Database) -> None:
    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    with database.session() as s:
        jobs.claim(s, "w", lease_seconds=0.05, max_attempts=3)
        repo.cancel_job(s, jid)
    time.sleep(0.1)
    with database.session() as s:
        jobs.requeue_expired(s, max_attempts=3)
    assert _job(database, jid).status == "canceled"


def test_release_gives_the_job_back(database: Database) -> None:
    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    with database.session() as s:
        jobs.claim(s, "w", lease_seconds=60, max_attempts=3)
        assert jobs.release(s, jid, "w")
        again = jobs.claim(s, "v", lease_seconds=60, max_attempts=3)
    assert again is not None
    assert again.id == jid
    assert again.attempts == 2


def _results(exterior: list[dict]) -> jobs.JobResults:  # type: ignore[type-arg]
    return jobs.JobResults(
        crs={"horizontal": "EPSG:25833", "vertical": "ellipsoidal"},
        angle_unit="deg",
        report={"sigma0": 1.0, "summary": {}},
        interior={"images": {}},
        exterior=exterior,
        points=[
            {
                "name": "P1",
                "role": "check",
                "used_as_control": False,
                "given": {"X": 1.0, "Y": 2.0, "Z": 3.0},
                "adjusted": {"X": 1.1, "Y": 2.0, "Z": 3.0},
                "residual": {"dX": 0.1, "dY": 0.0, "dZ": 0.0},
                "images": 3,
            }
        ],
        tie_points_file="projects/x/jobs/y/results/tie_points.npz",
        tie_points_count=0,
    )


def _eo(name: str) -> dict:  # type: ignore[type-arg]
    sig = dict.fromkeys(("X", "Y", "Z", "omega", "phi", "kappa"), 0.1)
    return {
        "image": name,
        "X": 1.0,
        "Y": 2.0,
        "Z": 3.0,
        "omega": 0.0,
        "phi": 0.0,
        "kappa": 0.0,
        "sigma": sig,
    }


def test_succeed_writes_all_results_with_the_status_or_nothing(database: Database) -> None:
    pid = _project(database)
    a, b = _queue(database, pid, 2)
    with database.session() as s:
        jobs.claim(s, "w", lease_seconds=60, max_attempts=3)
        jobs.claim(s, "w", lease_seconds=60, max_attempts=3)
        assert jobs.succeed(s, a, "w", _results([_eo("a.tif"), _eo("b.tif")]), {"adjust": 1.5})
        # Two rows for one image break a unique constraint half way: nothing may stay.
        with pytest.raises(IntegrityError):
            jobs.succeed(s, b, "w", _results([_eo("a.tif"), _eo("a.tif")]), {})
        s.rollback()
        count = {
            m.__name__: s.scalar(select(func.count()).select_from(m))
            for m in (Result, ResultExterior, ResultPoint)
        }
    assert count == {"Result": 1, "ResultExterior": 2, "ResultPoint": 1}
    ja, jb = _job(database, a), _job(database, b)
    assert (ja.status, ja.progress, ja.timings) == ("succeeded", 1.0, {"adjust": 1.5})
    assert jb.status == "running"
    assert jb.lease_owner == "w"


def test_cancel_is_not_lost_when_a_worker_claims_the_job_meanwhile(database: Database) -> None:
    # The API read the job as queued; a worker claims it before the cancel is written: the
    # cancel must still reach the running job (as its flag), not vanish.
    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    with database.session() as api:
        seen = repo.get_job(api, jid)  # the API's read (cancel_job reads it the same way)
        assert seen.status == "queued"
        with database.session() as w:
            assert jobs.claim(w, "w", lease_seconds=60, max_attempts=3) is not None
        job = repo.cancel_job(api, jid)
    assert job.status == "running"
    assert job.cancel_requested
    with database.session() as w:
        assert jobs.heartbeat(w, jid, "w", lease_seconds=60).cancel_requested


def test_succeed_writes_nothing_when_the_lease_is_lost_while_it_writes(
    database: Database,
) -> None:
    # The lease runs out and another worker takes the job between succeed's check of the lease
    # and its writes: the late worker must not mark the other's job succeeded.
    from sqlalchemy import event, update

    pid = _project(database)
    (jid,) = _queue(database, pid, 1)
    with database.session() as s:
        jobs.claim(s, "old", lease_seconds=60, max_attempts=3)

    fired: list[bool] = []

    def take_over(*_args: object) -> None:
        if fired:
            return
        fired.append(True)
        with database.session() as other:
            other.execute(update(Job).where(Job.id == jid).values(lease_owner="new"))
            other.commit()

    with database.session() as late:
        if not database.is_sqlite:
            pytest.skip("PostgreSQL holds the row lock of SELECT ... FOR UPDATE")
        event.listen(late, "before_flush", take_over)
        assert not jobs.succeed(late, jid, "old", _results([_eo("a.tif")]), {})
    job = _job(database, jid)
    assert (job.status, job.lease_owner) == ("running", "new")
    with database.session() as s:
        assert s.scalar(select(func.count()).select_from(Result)) == 0
