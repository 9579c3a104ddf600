"""Dependencies of the routes as typed ``Annotated`` aliases: the session, the storage, the
settings, the API key, paging."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from service.config import Settings
from service.db import Database
from service.repository import keys
from service.repository.common import MAX_LIMIT
from service.storage import Storage


def get_db(request: Request) -> Database:
    db: Database = request.app.state.db
    return db


def get_session(request: Request) -> Iterator[Session]:
    with get_db(request).session() as s:
        yield s


def get_storage(request: Request) -> Storage:
    storage: Storage = request.app.state.storage
    return storage


def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


SessionDep = Annotated[Session, Depends(get_session)]
StorageDep = Annotated[Storage, Depends(get_storage)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
DatabaseDep = Annotated[Database, Depends(get_db)]


_bearer = HTTPBearer(auto_error=False, description="An API key (`aerotri keys create NAME`).")


class KeyCache:
    """Keys found valid in the last ``ttl`` seconds, by their hash: a status request then
    costs no key query. A revoked key stops working within ``ttl`` (5 s) on every process."""

    def __init__(self, ttl: float = 5.0) -> None:
        self.ttl = ttl
        self._seen: dict[str, tuple[float, str]] = {}
        self._lock = threading.Lock()

    def lookup(self, key: str | None) -> str | None:
        """The key's id when it was found valid within ``ttl``; None: ask :meth:`check`."""
        if not key:
            return None
        with self._lock:
            hit = self._seen.get(keys.key_digest(key))
        if hit is not None and time.monotonic() - hit[0] < self.ttl:
            return hit[1]
        return None

    def check(self, db: Database, key: str | None) -> str:
        """The key's id; :class:`~service.errors.Unauthorized` for a missing or bad key."""
        if not key:
            with db.session() as s:
                return keys.authenticate(s, None).id
        digest = keys.key_digest(key)
        now = time.monotonic()
        with db.session() as s:
            key_id = keys.authenticate(s, key).id
        with self._lock:
            if len(self._seen) > 10000:
                self._seen.clear()
            self._seen[digest] = (now, key_id)
        return key_id


async def require_key(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    """The id of the caller's API key from ``Authorization: Bearer <key>`` (401 without a
    valid one). A key seen valid lately is answered from memory, on the event loop."""
    cache: KeyCache = request.app.state.keys
    key = credentials.credentials if credentials else None
    hit = cache.lookup(key)
    if hit is not None:
        return hit
    return await run_in_threadpool(cache.check, get_db(request), key)


Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="Items per page.")]
Cursor = Annotated[str | None, Query(description="next_cursor of the previous page.")]
