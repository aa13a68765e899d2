"""Offline plans: stored once, read by id within the player's scope."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, select

from app.db.models import Plan, Player
from app.repositories._util import utc

__all__ = ["PlanRow", "get", "insert", "many"]

_plan = cast(Table, Plan.__table__)
_pl = cast(Table, Player.__table__)


@dataclass(frozen=True)
class PlanRow:
    id: str
    player_id: int
    config_version: int
    start_date: dt.date
    days: int
    first_day: int
    basis: dict[str, Any]  # {"arms", "rewards", "observed"}: the history it was computed from
    entries: list[dict[str, Any]]  # per date: {"arm", "probabilities", "reason", "forced"}
    available_arms: tuple[int, ...] | None
    prior_snapshot_id: int | None
    created_at: dt.datetime

    def offset(self, date: dt.date) -> int | None:
        """The index of ``date`` among the plan's dates, None outside it."""
        i = (date - self.start_date).days
        return i if 0 <= i < self.days else None


_COLUMNS = (_plan.c.id, _plan.c.player_id, _plan.c.config_version, _plan.c.start_date, _plan.c.days,
            _plan.c.first_day, _plan.c.basis, _plan.c.entries, _plan.c.available_arms, _plan.c.prior_snapshot_id,
            _plan.c.created_at)


def _row(r: Any) -> PlanRow:
    return PlanRow(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], None if r[8] is None else tuple(r[8]), r[9],
                   utc(r[10]))


def insert(session: Connection, row: PlanRow) -> None:
    session.execute(_plan.insert().values(
        id=row.id, player_id=row.player_id, config_version=row.config_version, start_date=row.start_date,
        days=row.days, first_day=row.first_day, basis=row.basis, entries=row.entries,
        available_arms=None if row.available_arms is None else list(row.available_arms),
        prior_snapshot_id=row.prior_snapshot_id, created_at=row.created_at,
    ))


def get(session: Connection, experiment_id: int, external_id: str, plan_id: str) -> PlanRow | None:
    """The plan if it is one of this player's in this experiment (else None, as for an unknown id)."""
    r = session.execute(
        select(*_COLUMNS).select_from(_plan.join(_pl, _pl.c.id == _plan.c.player_id)).where(
            (_plan.c.id == plan_id) & (_pl.c.experiment_id == experiment_id) & (_pl.c.external_id == external_id)
        )
    ).first()
    return None if r is None else _row(r)


def many(session: Connection, plan_ids: Iterable[str]) -> dict[str, PlanRow]:
    """The plans of these ids (the caller's scope: ids read from its own decisions)."""
    ids = sorted(set(plan_ids))
    out: dict[str, PlanRow] = {}
    for i in range(0, len(ids), 500):
        for r in session.execute(select(*_COLUMNS).where(_plan.c.id.in_(ids[i:i + 500]))):
            row = _row(r)
            out[row.id] = row
    return out
