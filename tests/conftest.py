"""Shared test configuration."""

from __future__ import annotations

import pytest
from hypothesis import settings

settings.register_profile("default", deadline=None, max_examples=100)
settings.load_profile("default")


@pytest.fixture(scope="session")
def pg_admin() -> str:
    """The URL of the PostgreSQL server's database ``test`` (skip, saying so, when none)."""
    from tests.postgres import find_admin

    admin, reason = find_admin()
    if admin is None:
        pytest.skip(f"PostgreSQL not reachable on 127.0.0.1:5432 ({reason}): SQLite only")
    return admin
