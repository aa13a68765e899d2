"""The audit log: insert and read only (no statement here updates or deletes a row)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, func, select

from app.db.models import AuditEntry
from app.repositories._util import utc

__all__ = ["AuditRow", "count", "insert", "page"]

_audit = cast(Table, AuditEntry.__table__)


@dataclass(frozen=True)
class AuditRow:
    id: int
    at: dt.datetime
    experiment_id: int | None
    key_id: str
    role: str
    action: str
    object_id: str | None
    version_before: int | None
    version_after: int | None
    changed: bool
    detail: dict[str, Any] | None


def insert(
    session: Connection,
    *,
    at: dt.datetime,
    experiment_id: int | None,
    key_id: str,
    role: str,
    action: str,
    object_id: str | None,
    version_before: int | None,
    version_after: int | None,
    changed: bool,
    detail: dict[str, Any] | None,
) -> None:
    session.execute(
        _audit.insert().values(
            at=at, experiment_id=experiment_id, key_id=key_id, role=role, action=action, object_id=object_id,
            version_before=version_before, version_after=version_after, changed=changed,
            detail=detail,
        )
    )


def page(session: Connection, experiment_id: int, after_id: int, limit: int) -> list[AuditRow]:
    """The experiment's rows with id > ``after_id``, oldest first."""
    rows = session.execute(
        select(_audit)
        .where((_audit.c.experiment_id == experiment_id) & (_audit.c.id > after_id))
        .order_by(_audit.c.id)
        .limit(limit)
    ).all()
    return [
        AuditRow(r.id, utc(r.at), r.experiment_id, r.key_id, r.role, r.action, r.object_id, r.version_before,
                 r.version_after, bool(r.changed), r.detail)
        for r in rows
    ]


def count(session: Connection, experiment_id: int) -> int:
    return int(session.execute(
        select(func.count()).select_from(_audit).where(_audit.c.experiment_id == experiment_id)
    ).scalar_one())
