"""The audit log: one row per write to a study made with a key, in the write's own transaction.

Which writes: experiment create and update, key create and revoke, void, prior refresh (not the
players' own calls: next-arm, rewards, erasure). The service calls ``record`` in the unit of
work that makes the write, after the write: a request that fails rolls its row back with the
write, one that succeeds commits both. A request that succeeds without changing anything (an
update to the values stored already, a revocation of a revoked key, a repeated void, a refresh
answering an existing snapshot) still writes its row, with ``changed`` false, so every
successful write request is accounted for. Rows are never updated or deleted by the service
(the repository has no such statement); they go only with their experiment.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection

from app.repositories import audit as repo
from app.schemas.audit import AuditEntryOut, AuditPage

__all__ = ["AUDIT_COLUMNS", "CLI", "ENV_ADMIN", "Actor", "export_chunks", "list_page", "record"]

ENV_ADMIN = "STRIDE_ADMIN_KEY"  # the key id recorded for the deployment's admin key (environment)
CLI = "cli"  # the key id recorded for a write made on the command line

AUDIT_COLUMNS = (
    "id", "at", "experiment_id", "key_id", "role", "action", "object_id", "version_before", "version_after",
    "changed", "detail",
)


@dataclass(frozen=True)
class Actor:
    """Who makes a write: the key's id and its role."""

    key_id: str
    role: str


def record(
    session: Connection,
    actor: Actor,
    now: dt.datetime,
    action: str,
    experiment_id: int | None,
    object_id: str | int | None = None,
    *,
    before: int | None = None,
    after: int | None = None,
    changed: bool = True,
    **detail: Any,
) -> None:
    repo.insert(
        session, at=now, experiment_id=experiment_id, key_id=actor.key_id, role=actor.role, action=action,
        object_id=None if object_id is None else str(object_id), version_before=before, version_after=after,
        changed=changed, detail=detail or None,
    )


def _out(row: repo.AuditRow) -> AuditEntryOut:
    return AuditEntryOut(
        id=row.id, at=row.at, experiment_id=row.experiment_id, key_id=row.key_id, role=row.role,
        action=row.action,  # type: ignore[arg-type]
        object_id=row.object_id, version_before=row.version_before, version_after=row.version_after,
        changed=row.changed, detail=row.detail or {},
    )


def list_page(session: Connection, experiment_id: int, after_id: int, limit: int) -> AuditPage:
    """A page of the experiment's rows, oldest first (the caller checked the experiment exists)."""
    rows = repo.page(session, experiment_id, after_id, limit)
    return AuditPage(
        items=[_out(r) for r in rows],
        total=repo.count(session, experiment_id),
        next_after_id=rows[-1].id if len(rows) == limit else None,
    )


def _fields(row: repo.AuditRow) -> dict[str, Any]:
    out = _out(row).model_dump(mode="json")
    return {c: out[c] for c in AUDIT_COLUMNS}


def export_chunks(
    read: Callable[[], AbstractContextManager[Connection]], experiment_id: int, fmt: str, batch: int
) -> Iterator[str]:
    """The experiment's audit rows as CSV (with a header; detail as JSON text) or JSON Lines,
    oldest first, one page per chunk, each page read in its own read transaction."""
    after = 0
    if fmt == "csv":
        yield ",".join(AUDIT_COLUMNS) + "\n"
    while True:
        with read() as session:
            rows = repo.page(session, experiment_id, after, batch)
        if not rows:
            return
        buf = io.StringIO()
        if fmt == "csv":
            writer = csv.writer(buf, lineterminator="\n")
            for r in rows:
                f = _fields(r)
                f["detail"] = json.dumps(f["detail"], sort_keys=True)
                writer.writerow("" if f[c] is None else f[c] for c in AUDIT_COLUMNS)
        else:
            buf.writelines(json.dumps(_fields(r)) + "\n" for r in rows)
        yield buf.getvalue()
        if len(rows) < batch:
            return
        after = rows[-1].id
