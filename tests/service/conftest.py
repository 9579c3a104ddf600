"""A database for the service tests: SQLite in a temporary folder, and PostgreSQL on loopback
when it is there (a database of its own per test session, dropped at the end)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from service.db import Database, open_database
from tests.postgres import pg_database


@pytest.fixture(scope="session")
def postgres_url(pg_admin: str) -> Iterator[str]:
    with pg_database(pg_admin, "aerotri_test") as url:
        yield url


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
