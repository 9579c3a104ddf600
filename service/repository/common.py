"""What the repository's modules share: paging by cursor, a row of a project by id, the
check of a number, the commits that turn a unique-constraint race into a conflict and an
update of a row deleted meanwhile into a 404, and the database's own upsert
(``INSERT ... ON CONFLICT DO UPDATE``) for writes that add or update by a unique key."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from sqlalchemy import ColumnElement, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.exc import StaleDataError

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


def commit_or_gone(s: Session, gone: str) -> None:
    """Commit the changes of rows read before; a row that another request deleted meanwhile
    (its UPDATE matches no row) is :class:`NotFound` ``gone``, as the next request would say."""
    try:
        s.commit()
    except StaleDataError as exc:
        s.rollback()
        raise NotFound(gone) from exc


#: The dialects whose ``INSERT ... ON CONFLICT (key) DO UPDATE`` :func:`upsert` uses (both
#: SQLAlchemy constructs take the same ``index_elements``, ``set_`` and ``excluded``).
_UPSERT_INSERTS: dict[str, Callable[[Any], Any]] = {
    "sqlite": sqlite.insert,
    "postgresql": postgresql.insert,
}


def upsert(
    s: Session,
    model: type[T],
    rows: Sequence[Mapping[str, Any]],
    key: Sequence[str],
    set_: Callable[[Any, Any], Mapping[str, Any]],
    conflict: str,
) -> dict[tuple[Any, ...], T]:
    """Add each of ``rows`` (every column of a new row, its new id among them), or update the
    row that has its ``key`` already, in one statement per batch, in the session's transaction
    (not committed here); the rows as stored now, by their key's values.

    ``set_(table_columns, excluded)`` gives the columns to change in an existing row (from
    ``excluded``, the values offered for insertion, or from the existing row's own columns);
    the others, its id and ``created_at`` among them, stay. The database decides between adding
    and updating, atomically, so two requests writing the same key at once both succeed and
    leave one row: the one that comes second updates what the first added (on PostgreSQL it
    waits for the first's transaction; SQLite has one writer at a time). The rows are written
    in the order of their keys, so that two transactions that write overlapping sets of rows
    take the rows' locks in the same order (no deadlock). A foreign key that fails, e.g. the
    project or an image deleted meanwhile, rolls back and is :class:`Conflict` ``conflict``.
    """
    if not rows:
        return {}
    dialect = s.get_bind().dialect.name
    insert = _UPSERT_INSERTS.get(dialect)
    if insert is None:
        raise NotImplementedError(
            f"upserts on {dialect!r}: the service runs on SQLite or PostgreSQL"
        )
    stmt = insert(model)
    stmt = stmt.on_conflict_do_update(
        index_elements=list(key), set_=dict(set_(stmt.table.c, stmt.excluded))
    )
    ordered = sorted(rows, key=lambda r: tuple(r[k] for k in key))
    try:
        written = s.scalars(
            stmt.returning(model), ordered, execution_options={"populate_existing": True}
        ).all()
    except IntegrityError as exc:
        s.rollback()
        raise Conflict(conflict) from exc
    return {tuple(getattr(r, k) for k in key): r for r in written}
