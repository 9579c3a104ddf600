"""PostgreSQL for the tests: the server on loopback (trust auth, database ``test``) when it is
there; each use gets a database of its own, made here and dropped at the end."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import sqlalchemy as sa

PG_ADMIN = (
    "postgresql+psycopg://postgres@127.0.0.1:5432/test",
    "postgresql+psycopg://root@127.0.0.1:5432/test",
)


def find_admin() -> tuple[str | None, str]:
    """The first admin URL that connects, or None and why none did."""
    reason = "no URL tried"
    for url in PG_ADMIN:
        try:
            eng = sa.create_engine(url, isolation_level="AUTOCOMMIT")
            with eng.connect() as c:
                c.execute(sa.text("SELECT 1"))
            eng.dispose()
            return url, ""
        except Exception as exc:  # not there, or no such role
            reason = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0]}"
    return None, reason


@contextmanager
def pg_database(admin: str, prefix: str) -> Iterator[str]:
    """A database of its own on the server (made here, dropped at the end)."""
    name = f"{prefix}_{uuid.uuid4().hex[:10]}"
    eng = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with eng.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        eng.dispose()
