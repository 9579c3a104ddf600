"""/healthz, /readyz and /v1/info"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends
from fastapi.responses import JSONResponse

from service.repository import service as repo
from service.versions import UNKNOWN, package_version

from ..deps import DatabaseDep, StorageDep, require_key
from ..schemas import Info
from ._common import problems

router = APIRouter(tags=["service"])


@router.get("/healthz")
def healthz() -> dict[str, str]:
    """The process lives (no key needed)."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "Database or storage unreachable"}})
def readyz(db: DatabaseDep, storage: StorageDep) -> Any:
    """The database and the storage are reachable (no key needed); 503 otherwise."""
    checks: dict[str, str] = {}
    for name, check in (("database", db.ping), ("storage", storage.check)):
        try:
            check()
            checks[name] = "ok"
        except Exception as exc:
            checks[name] = f"{type(exc).__name__}: {exc}"
    ok = all(v == "ok" for v in checks.values())
    return JSONResponse(
        {"status": "ok" if ok else "unavailable", "checks": checks}, status_code=200 if ok else 503
    )


@router.get(
    "/v1/info", response_model=Info, responses=problems(), dependencies=[Depends(require_key)]
)
def info(db: DatabaseDep) -> Info:
    """Versions of aerotri, pycolmap, COLMAP and PROJ; queue depth; workers seen."""
    from service.crs import proj_versions

    versions = {
        "aerotri": package_version("aerotri"),
        "pycolmap": package_version("pycolmap"),
        "colmap": UNKNOWN,
        **proj_versions(),
    }
    with db.session() as s:
        queue = repo.queue_depth(s)
        seen = repo.workers_seen(s)
    workers = [
        {
            "id": w.id,
            "started_at": w.started_at,
            "last_seen_at": w.last_seen_at,
            "job_id": w.job_id,
            "versions": w.versions,
        }
        for w in seen
    ]
    for key in ("pycolmap", "colmap"):
        found = next((w.versions[key] for w in seen if key in w.versions), None)
        versions[key] = found or f"{versions.get(key, UNKNOWN)} (no worker has reported yet)"
    return Info(versions=versions, queue=queue, workers=workers)
