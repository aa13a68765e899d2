"""Delivery reports: whether a decision's intervention reached the player."""

from __future__ import annotations

import datetime as dt
from typing import cast

from sqlalchemy import Connection, Table, bindparam, update

from app.db.models import Decision
from app.repositories.players import _SCOPE

__all__ = ["replace_delivery", "set_delivery_if_unset"]

_dec = cast(Table, Decision.__table__)


_SET_DELIVERY = (
    update(_dec)
    .where((_dec.c.id == bindparam("decision_id")) & _dec.c.delivered.is_(None) & _SCOPE)
    .values(delivered=bindparam("new_delivered"), delivered_at=bindparam("at"))
)


def set_delivery_if_unset(
    session: Connection, experiment_id: int, external_id: str, decision_id: str, delivered: bool, at: dt.datetime
) -> bool:
    """Record whether a decision of this player was delivered, if not reported yet; True if this call did."""
    result = session.execute(_SET_DELIVERY, {
        "decision_id": decision_id, "experiment_id": experiment_id, "external_id": external_id,
        "new_delivered": delivered, "at": at,
    })
    return result.rowcount == 1


def replace_delivery(session: Connection, decision_id: str, delivered: bool, at: dt.datetime) -> None:
    session.execute(update(_dec).where(_dec.c.id == decision_id).values(delivered=delivered, delivered_at=at))
