"""Voided decisions: a decision moved out of its player's log into ``voided_decisions``."""

from __future__ import annotations

import dataclasses
import datetime as dt
from dataclasses import dataclass
from typing import cast

from sqlalchemy import Connection, Table, delete, func, select

from app.db.models import Decision, VoidedDecision
from app.repositories._util import utc
from app.repositories.players import _DECISION_COLUMNS, DecisionRow, _decision

__all__ = ["VoidedRow", "decision", "delete_unrewarded", "get_voided", "insert_voided", "latest_day"]

_dec = cast(Table, Decision.__table__)
_void = cast(Table, VoidedDecision.__table__)


@dataclass(frozen=True)
class VoidedRow:
    decision: DecisionRow
    voided_at: dt.datetime
    voided_by: str
    reason: str | None


def decision(session: Connection, player_id: int, decision_id: str) -> DecisionRow | None:
    row = session.execute(
        select(*_DECISION_COLUMNS).where((_dec.c.id == decision_id) & (_dec.c.player_id == player_id))
    ).first()
    return _decision(row) if row else None


def latest_day(session: Connection, player_id: int) -> int | None:
    value = session.execute(select(func.max(_dec.c.day)).where(_dec.c.player_id == player_id)).scalar()
    return None if value is None else int(value)


def delete_unrewarded(session: Connection, player_id: int, decision_id: str) -> DecisionRow | None:
    """Delete the decision if it still has no reward; the deleted row, or None.

    On PostgreSQL a concurrent reward's update makes this wait, and then match nothing."""
    row = session.execute(
        delete(_dec)
        .where((_dec.c.id == decision_id) & (_dec.c.player_id == player_id) & _dec.c.steps.is_(None))
        .returning(*_DECISION_COLUMNS)
    ).first()
    return _decision(row) if row else None


def insert_voided(
    session: Connection, row: DecisionRow, voided_at: dt.datetime, voided_by: str, reason: str | None
) -> None:
    session.execute(
        _void.insert().values(
            **dataclasses.asdict(row), voided_at=voided_at, voided_by=voided_by, void_reason=reason
        )
    )


def get_voided(session: Connection, player_id: int, decision_id: str) -> VoidedRow | None:
    cols = [_void.c[c.name] for c in _DECISION_COLUMNS]
    row = session.execute(
        select(*cols, _void.c.voided_at, _void.c.voided_by, _void.c.void_reason).where(
            (_void.c.id == decision_id) & (_void.c.player_id == player_id)
        )
    ).first()
    if row is None:
        return None
    return VoidedRow(_decision(row), utc(row.voided_at), row.voided_by, row.void_reason)

