"""Dependencies of the routes as typed ``Annotated`` aliases: the session, the storage, the
settings, the API key, paging."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service import repository as repo
from service.config import Settings
from service.db import ApiKey, Database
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


def require_key(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> ApiKey:
    """The caller's API key from ``Authorization: Bearer <key>`` (401 without a valid one)."""
    with get_db(request).session() as s:
        return repo.authenticate(s, credentials.credentials if credentials else None)


Limit = Annotated[int, Query(ge=1, le=repo.MAX_LIMIT, description="Items per page.")]
Cursor = Annotated[str | None, Query(description="next_cursor of the previous page.")]
