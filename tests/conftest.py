"""Shared test configuration."""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest
from hypothesis import settings

if TYPE_CHECKING:
    from tests.synth_cache import SynthCache
    from workers.cache import StageCache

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


@pytest.fixture(scope="session")
def synth_blocks(tmp_path_factory: pytest.TempPathFactory) -> SynthCache:
    """Synthetic blocks by write_block options, each rendered once per session (shared
    folders: copy one to change it; tests/synth_cache.py)."""
    from tests.synth_cache import SynthCache

    return SynthCache(tmp_path_factory.mktemp("synth-cache"))


@pytest.fixture(scope="session")
def stage_cache(tmp_path_factory: pytest.TempPathFactory) -> StageCache:
    """One stage cache (workers/cache.py) for the session: pipeline runs of the same images,
    cameras and matching options, in any module, share interior orientation, features,
    matches and the SfM model (the keys are content addresses)."""
    from workers.cache import StageCache

    return StageCache(tmp_path_factory.mktemp("stage-cache"), max_bytes=20 * 10**9)
