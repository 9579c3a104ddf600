"""The engine and sessions: SQLite (WAL, foreign keys, busy timeout) or any SQLAlchemy URL.

``open_database(settings)`` makes the data folder, connects, and applies the Alembic
migrations (``service/db/migrations``) up to the newest, so a fresh data folder and an old one
both start on the current schema. Nothing connects at import time.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).with_name("migrations")


def _sqlite_pragmas(busy_timeout_ms: int) -> Any:
    def on_connect(dbapi_connection: Any, _record: Any) -> None:
        cur = dbapi_connection.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    return on_connect


class Database:
    """One engine and its session factory."""

    def __init__(self, url: str, *, busy_timeout_ms: int = 30000) -> None:
        self.url = url
        self.is_sqlite = url.startswith("sqlite")
        kwargs: dict[str, Any] = {"pool_pre_ping": not self.is_sqlite}
        if self.is_sqlite:
            # One connection per thread; the API's threadpool and the worker's heartbeat thread
            # each get their own (SQLite serialises writers itself, waiting up to busy_timeout).
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": busy_timeout_ms / 1e3}
        # As many connections as the API's threadpool has threads (40), so that a burst of
        # requests does not queue for a connection.
        kwargs["pool_size"], kwargs["max_overflow"] = 20, 30
        self.engine: Engine = create_engine(url, **kwargs)
        if self.is_sqlite:
            event.listen(self.engine, "connect", _sqlite_pragmas(busy_timeout_ms))
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that rolls back on error and always closes."""
        s = self.sessions()
        try:
            yield s
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def migrate(self) -> None:
        """Apply the Alembic migrations up to head (idempotent)."""
        import logging

        from alembic import command
        from alembic.config import Config

        logging.getLogger("alembic").setLevel(logging.WARNING)
        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS))
        with self.engine.begin() as conn:
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")

    def ping(self) -> None:
        """Raise if the database cannot be reached."""
        with self.engine.connect() as conn:
            conn.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()


def open_database(url: str, *, busy_timeout_ms: int = 30000, migrate: bool = True) -> Database:
    """Connect to ``url`` (making the folder of an SQLite file) and migrate it."""
    if url.startswith("sqlite:///"):
        Path(url.removeprefix("sqlite:///")).parent.mkdir(parents=True, exist_ok=True)
    db = Database(url, busy_timeout_ms=busy_timeout_ms)
    if migrate:
        db.migrate()
    return db
