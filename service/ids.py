"""Identifiers and times: ULIDs (sortable by creation, so a cursor is the last id) and UTC now.

ULID layout (https://github.com/ulid/spec): 48 bits of milliseconds since the Unix epoch, then
80 random bits, written as 26 characters of Crockford's base32. Within one process, ids made in
the same millisecond increase monotonically (the random part is incremented).
"""

from __future__ import annotations

import datetime as dt
import os
import threading
import time

_ALPHABET = "0123456789ABCDEFGHJKMNPQRSTVWXYZ"
_lock = threading.Lock()
_last = [0, 0]  # ms, random


def new_id() -> str:
    """A new ULID string (26 characters, lexicographically ordered by creation time)."""
    with _lock:
        ms = time.time_ns() // 1_000_000
        if ms <= _last[0]:
            ms = _last[0]
            rnd = (_last[1] + 1) & ((1 << 80) - 1)
        else:
            rnd = int.from_bytes(os.urandom(10), "big")
        _last[0], _last[1] = ms, rnd
    value = (ms << 80) | rnd
    return "".join(_ALPHABET[(value >> (5 * i)) & 31] for i in range(25, -1, -1))


def is_id(text: str) -> bool:
    return len(text) == 26 and all(c in _ALPHABET for c in text)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def rfc3339(t: dt.datetime | None) -> str | None:
    """``2026-12-14T04:12:40.123456Z`` (UTC), or None."""
    if t is None:
        return None
    if t.tzinfo is None:
        t = t.replace(tzinfo=dt.UTC)
    return t.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")
