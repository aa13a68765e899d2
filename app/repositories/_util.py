from __future__ import annotations

import datetime as dt
from typing import Any, overload

from sqlalchemy import Connection
from sqlalchemy.dialects import postgresql, sqlite


@overload
def utc(value: dt.datetime) -> dt.datetime: ...
@overload
def utc(value: None) -> None: ...
def utc(value: dt.datetime | None) -> dt.datetime | None:
    """SQLite returns naive datetimes for what was stored as UTC."""
    if value is None or value.tzinfo is not None:
        return value
    return value.replace(tzinfo=dt.UTC)


BACKENDS = ("postgresql", "sqlite")


def insert_ignoring_conflicts(session: Connection, table: Any) -> Any:
    """``INSERT ... ON CONFLICT DO NOTHING`` for the session's backend."""
    return insert_ignoring_conflicts_for(session.dialect.name, table)


def insert_ignoring_conflicts_for(name: str, table: Any) -> Any:
    """``INSERT ... ON CONFLICT DO NOTHING`` for the backend named ``name``."""
    if name == "postgresql":
        return postgresql.insert(table).on_conflict_do_nothing()
    if name == "sqlite":
        return sqlite.insert(table).on_conflict_do_nothing()
    raise NotImplementedError(f"unsupported database backend {name!r}")
