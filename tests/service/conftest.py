"""A database for the service tests: SQLite in a temporary folder, and PostgreSQL on loopback
when it is there (a database of its own per test session, dropped at the end)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from service.db import Database, open_database

PG_ADMIN = (
    "postgresql+psycopg://postgres@127.0.0.1:5432/test",
    "postgresql+psycopg://root@127.0.0.1:5432/test",
)


def _pg_admin() -> tuple[str | None, str]:
    import sqlalchemy as sa

    reason = "no URL tried"
    for url in PG_ADMIN:
        try:
            eng = sa.create_engine(url, isolation_level="AUTOCOMMIT")
            with eng.connect() as c:
                c.execute(sa.text("SELECT 1"))
            eng.dispose()
            return url, ""
        except Exception as exc:  # not there, or no such role
            reason = f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    return None, reason


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    import sqlalchemy as sa

    admin, reason = _pg_admin()
    if admin is None:
        pytest.skip(f"PostgreSQL not reachable on 127.0.0.1:5432 ({reason}); SQLite only")
    name = f"aerotri_test_{uuid.uuid4().hex[:10]}"
    eng = sa.create_engine(admin, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(sa.text(f'CREATE DATABASE "{name}"'))
    try:
        yield admin.rsplit("/", 1)[0] + f"/{name}"
    finally:
        with eng.connect() as c:
            c.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        eng.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def database(
    request: pytest.FixtureRequest,
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[Database]:
    """A migrated, empty database on each backend."""
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path_factory.mktemp('db') / 'aerotri.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    db = open_database(url)
    try:
        yield db
    finally:
        if request.param == "postgresql":
            from service.db.models import Base

            with db.engine.begin() as conn:
                for table in reversed(Base.metadata.sorted_tables):
                    conn.execute(table.delete())
        db.dispose()
