"""What /v1/info reports: the queue's depth and the workers seen (each reports itself)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service.db.models import Job, Worker
from service.ids import utcnow
from service.repository.common import ACTIVE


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
