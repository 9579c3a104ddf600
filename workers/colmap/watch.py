"""Calling pycolmap: cancellation, progress, errors and the database.

:class:`_Watch` polls the job's ``cancel`` from a helper thread while pycolmap runs and fires
pycolmap's ``CancellationToken``; :class:`_RowCounter` reports the progress of extraction and
matching from a separate process; :func:`_pycolmap_call` translates pycolmap's exceptions
into ours; :func:`_database` opens the COLMAP database with named errors (the package's
docstring, Cancellation).
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import pycolmap

from ..errors import Cancelled
from .types import CancelCheck, ColmapDatabaseError, ColmapError, ProgressCallback

#: How often :class:`_Watch` asks ``cancel`` while pycolmap runs (seconds).
_WATCH_INTERVAL_S = 0.05


class _Watch:
    """Polls ``cancel`` from a helper thread while pycolmap runs and fires the token."""

    def __init__(self, cancel: CancelCheck | None, what: str) -> None:
        self.cancel = cancel
        self.what = what
        self.token = pycolmap.CancellationToken()
        self.fired = False
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def poll(self) -> bool:
        """Ask ``cancel`` (any thread); fire the token when it says so or raises."""
        if self.cancel is None or self.fired:
            return self.fired
        try:
            cancelled = bool(self.cancel())
        except BaseException as exc:  # re-raised in the calling thread
            self.error = exc
            cancelled = True
        if cancelled:
            self.fired = True
            self.token.cancel()
        return cancelled

    def check(self) -> None:
        """Raise :class:`Cancelled` (or the cancel check's own error) if cancelled."""
        self.poll()
        if self.error is not None:
            raise self.error
        if self.fired:
            raise Cancelled(f"cancelled during {self.what}")

    def _run(self) -> None:
        while not self._stop.wait(_WATCH_INTERVAL_S):
            if self.poll():
                return

    def __enter__(self) -> _Watch:
        self.check()
        if self.cancel is not None:
            self._thread = threading.Thread(
                target=self._run, name=f"colmap-cancel-{self.what}", daemon=True
            )
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


#: How often the progress of extraction and matching is read from the database (seconds).
_PROGRESS_INTERVAL_S = 0.5


#: The counting process of :class:`_RowCounter`: prints the table's row count every interval
#: until its parent ends or closes its stdin.
_COUNTER_SCRIPT = """
import os, select, sqlite3, sys
uri, table, interval = sys.argv[1], sys.argv[2], float(sys.argv[3])
parent = os.getppid()
while os.getppid() == parent:
    try:
        con = sqlite3.connect(uri, uri=True, timeout=0.2)
        try:
            n = con.execute("SELECT COUNT(*) FROM " + table).fetchone()[0]
        finally:
            con.close()
        print(n, flush=True)
    except sqlite3.Error:
        pass
    if select.select([sys.stdin], [], [], interval)[0]:
        break
"""


class _RowCounter:
    """Reports the progress of a pycolmap call that writes one row per unit of work (a
    ``keypoints`` row per image extracted, a ``matches`` row per pair matched) by counting the
    table's rows while pycolmap works.

    The count is taken in a separate small process (Python's sqlite3, read-only), never in
    this one: pycolmap links its own SQLite, and two SQLite libraries in one process break
    each other's POSIX locks (closing one's file descriptor drops the other's locks; measured:
    pycolmap died with SIGBUS in its WAL checkpoint when this process read the database with
    the standard library's sqlite3). Across processes SQLite's locking holds, and COLMAP keeps
    its database in WAL mode, so the reader neither blocks the writer nor sees half a row.
    ``progress(done, total)`` is called from a helper thread with counts that only grow, and
    with the total once the call has succeeded.
    """

    def __init__(
        self,
        database_path: Path,
        table: Literal["keypoints", "matches"],
        total: int,
        progress: ProgressCallback | None,
        *,
        base: int = 0,
        interval: float | None = None,
    ) -> None:
        self.uri = f"{Path(database_path).resolve().as_uri()}?mode=ro"
        self.table = table
        self.total = int(total)
        self.progress = progress
        self.base = base
        self.interval = _PROGRESS_INTERVAL_S if interval is None else interval
        self.done = 0
        self._proc: subprocess.Popen[str] | None = None
        self._thread: threading.Thread | None = None

    def _seen(self, n: int) -> None:
        done = min(max(n - self.base, 0), self.total)
        if done > self.done and self.progress is not None:
            self.done = done
            self.progress(done, self.total)

    def _run(self) -> None:
        assert self._proc is not None
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            with contextlib.suppress(ValueError):
                self._seen(int(line))

    def __enter__(self) -> _RowCounter:
        if self.progress is None or self.total <= 0:
            return self
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _COUNTER_SCRIPT, self.uri, self.table, str(self.interval)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
        except OSError:  # no progress within the call, the call itself goes on
            return self
        self._thread = threading.Thread(
            target=self._run, name=f"colmap-progress-{self.table}", daemon=True
        )
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._proc is not None:
            assert self._proc.stdin is not None
            with contextlib.suppress(OSError):
                self._proc.stdin.close()  # the counter ends at once
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._thread is not None:
            self._thread.join()
        if self._proc is not None and self._proc.stdout is not None:
            self._proc.stdout.close()
        if exc[0] is None and self.progress is not None and self.done < self.total:
            self.done = self.total
            self.progress(self.total, self.total)


@contextlib.contextmanager
def _pycolmap_call(watch: _Watch, error: type[ColmapError], context: str) -> Iterator[None]:
    """Translate pycolmap's exceptions (and its cancellation) into ours."""
    try:
        yield
    except InterruptedError as exc:  # pycolmap's ThrowCancelled
        if watch.error is not None:
            raise watch.error from exc
        raise Cancelled(f"cancelled during {watch.what}") from exc
    except Cancelled:
        raise
    except (RuntimeError, ValueError, OSError, TypeError) as exc:
        if watch.fired:
            raise Cancelled(f"cancelled during {watch.what}") from exc
        raise error(f"{context}: pycolmap failed: {exc}") from exc
    watch.check()


def _open_db(database_path: Path) -> pycolmap.Database:
    if not Path(database_path).is_file():
        raise ColmapDatabaseError(f"database {database_path} does not exist")
    try:
        return pycolmap.Database.open(Path(database_path))
    except (RuntimeError, ValueError, OSError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: cannot be opened: {exc}") from exc


@contextlib.contextmanager
def _database(database_path: Path) -> Iterator[pycolmap.Database]:
    db = _open_db(database_path)
    try:
        yield db
    except (RuntimeError, ValueError) as exc:
        raise ColmapDatabaseError(f"database {database_path}: {exc}") from exc
    finally:
        db.close()
