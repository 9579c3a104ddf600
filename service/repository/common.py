"""What the repository's modules share: paging by cursor, a row of a project by id, the
check of a number, the commit that turns a unique-constraint race into a conflict."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from sqlalchemy import ColumnElement, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.errors import Conflict, InvalidInput, NotFound
from service.ids import is_id

T = TypeVar("T")

MAX_LIMIT = 1000
ACTIVE = ("queued", "running")


@dataclass(frozen=True)
class Page(Generic[T]):
    items: list[T]
    next_cursor: str | None


def page(
    s: Session, model: Any, where: Sequence[ColumnElement[bool]], limit: int, cursor: str | None
) -> Page[Any]:
    """Rows ordered by id (ULIDs: creation order); the cursor is the last id returned."""
    if not 1 <= limit <= MAX_LIMIT:
        raise InvalidInput(f"limit: must be 1 to {MAX_LIMIT}, got {limit}", loc=["query", "limit"])
    q = select(model).where(*where)
    if cursor is not None:
        if not is_id(cursor):
            raise InvalidInput(
                f"cursor: not a cursor of this list: {cursor!r}", loc=["query", "cursor"]
            )
        q = q.where(model.id > cursor)
    rows = list(s.scalars(q.order_by(model.id).limit(limit + 1)))
    more = len(rows) > limit
    rows = rows[:limit]
    return Page(rows, rows[-1].id if more and rows else None)


def get_row(s: Session, model: type[T], kind: str, id_: str, project_id: str | None = None) -> T:
    row = s.get(model, id_)
    if row is None or (project_id is not None and row.project_id != project_id):  # type: ignore[attr-defined]
        raise NotFound(f"{kind} {id_!r} not found")
    return row


def finite(value: float, loc: list[str | int]) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidInput(f"{'.'.join(map(str, loc))}: must be a finite number", loc=loc)
    return float(value)


def commit_or_conflict(s: Session, conflict: str) -> None:
    try:
        s.commit()
    except IntegrityError as exc:
        s.rollback()
        raise Conflict(conflict) from exc
