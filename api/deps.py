"""Dependencies of the routes as typed ``Annotated`` aliases: the session, the storage, the
settings, the API key, paging."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.security.utils import get_authorization_scheme_param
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


#: The request state's entry of the caller's key id, set by the gate (api/gate.py).
KEY_ID = "key_id"


def bearer_key(authorization: str | None) -> str | None:
    """The key of an ``Authorization: Bearer <key>`` header (as :class:`HTTPBearer` reads it);
    None for none or another scheme."""
    scheme, credentials = get_authorization_scheme_param(authorization)
    if not (scheme and credentials) or scheme.lower() != "bearer":
        return None
    return credentials


def check_key(db: Database, key: str | None) -> str:
    """The key's id; :class:`~service.errors.Unauthorized` for a missing, unknown or revoked
    key. One query by the key's hash (a unique index) on every request, so a revoked key is
    refused from the next request on, by every process of the server."""
    with db.session() as s:
        return keys.authenticate(s, key).id


async def require_key(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> str:
    """The id of the caller's API key from ``Authorization: Bearer <key>`` (401 without a
    valid one). The gate (api/gate.py) has checked it before the body was read; a request
    that did not pass the gate is checked here."""
    key_id: str | None = getattr(request.state, KEY_ID, None)
    if key_id is not None:
        return key_id
    key = credentials.credentials if credentials else None
    return await run_in_threadpool(check_key, get_db(request), key)


Limit = Annotated[int, Query(ge=1, le=MAX_LIMIT, description="Items per page.")]
Cursor = Annotated[str | None, Query(description="next_cursor of the previous page.")]
