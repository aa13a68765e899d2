"""Read-only queries over an experiment's whole decision log: evaluation input, export, report.

Nothing here writes. The evaluation and export queries stream (``yield_per`` / keyset pages), so
their memory does not grow with the experiment; the report is SQL aggregates.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from sqlalchemy import Connection, Float, Table, Text, case, func, select, tuple_
from sqlalchemy import cast as sql_cast

from app.db.models import Decision, Player
from app.repositories._util import utc

__all__ = [
    "ArmTotals",
    "ContextGroups",
    "DayAggregate",
    "DayArmCount",
    "ExportRow",
    "arm_totals",
    "context_groups",
    "count_decisions",
    "day_aggregates",
    "day_arm_counts",
    "evaluation_rows",
    "export_page",
    "version_numbers",
]

_pl = cast(Table, Player.__table__)
_dec = cast(Table, Decision.__table__)

def _scope(experiment_id: int) -> Any:
    return _dec.c.player_id.in_(select(_pl.c.id).where(_pl.c.experiment_id == experiment_id).scalar_subquery())


def count_decisions(session: Connection, experiment_id: int) -> tuple[int, int]:
    """(decisions, decisions with steps) of the experiment."""
    row = session.execute(
        select(func.count(), func.count(_dec.c.steps)).where(_scope(experiment_id))
    ).one()
    return int(row[0]), int(row[1])


def version_numbers(session: Connection, experiment_id: int) -> list[int]:
    """The config versions the experiment's decisions were made with, ascending."""
    rows = session.execute(
        select(_dec.c.config_version).where(_scope(experiment_id)).distinct().order_by(_dec.c.config_version)
    ).all()
    return [int(r[0]) for r in rows]


def _probabilities_text() -> Any:
    # The stored JSON text as it is: callers parse a whole batch at once or pass it through.
    return sql_cast(_dec.c.probabilities, Text)


def evaluation_rows(session: Connection, experiment_id: int, batch: int = 20_000) -> Iterator[list[Any]]:
    """Batches of (player, day, arm_index, steps, propensity, probabilities JSON text or None,
    config_version, available_arms JSON text or None, delivered, plan_id, date, context JSON text or None)
    rows ordered by player and day, streamed (a server-side cursor on PostgreSQL)."""
    stmt = (
        select(
            _dec.c.player_id, _dec.c.day, _dec.c.arm_index, _dec.c.steps, _dec.c.propensity,
            _probabilities_text(), _dec.c.config_version, sql_cast(_dec.c.available_arms, Text), _dec.c.delivered,
            _dec.c.plan_id, _dec.c.date, _dec.c.context,
        )
        .where(_scope(experiment_id))
        .order_by(_dec.c.player_id, _dec.c.day)
    )
    result = session.execution_options(yield_per=batch).execute(stmt)
    try:
        for part in result.partitions():
            yield list(part)
    finally:
        result.close()


@dataclass(frozen=True)
class ExportRow:
    internal_player: int
    player_id: str
    day: int
    date: dt.date
    arm_index: int
    probabilities: str | None  # JSON text of the list
    propensity: float
    reason: str | None
    config_version: int
    steps: int | None
    created_at: dt.datetime
    rewarded_at: dt.datetime | None
    available_arms: str | None = None  # JSON text of the arm indices (None: every arm)
    delivered: bool | None = None
    delivered_at: dt.datetime | None = None
    plan_id: str | None = None
    context: str | None = None  # JSON text of the day's context values (None: none sent)


_EXPORT = (
    select(
        _dec.c.player_id, _pl.c.external_id, _dec.c.day, _dec.c.date, _dec.c.arm_index, _probabilities_text(),
        _dec.c.propensity, _dec.c.reason, _dec.c.config_version, _dec.c.steps, _dec.c.created_at,
        _dec.c.rewarded_at, sql_cast(_dec.c.available_arms, Text), _dec.c.delivered, _dec.c.delivered_at,
        _dec.c.plan_id, _dec.c.context,
    )
    .select_from(_dec.join(_pl, _pl.c.id == _dec.c.player_id))
    .order_by(_dec.c.player_id, _dec.c.day)
)


def export_page(
    session: Connection, experiment_id: int, after: tuple[int, int] | None, limit: int
) -> list[ExportRow]:
    """Up to ``limit`` decisions after the (player, day) key ``after``, in (player, day) order."""
    stmt = _EXPORT.where(_pl.c.experiment_id == experiment_id)
    if after is not None:
        stmt = stmt.where(tuple_(_dec.c.player_id, _dec.c.day) > tuple_(*after))
    rows = session.execute(stmt.limit(limit)).all()
    return [
        ExportRow(
            r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9], utc(r[10]),
            utc(r[11]), r[12], None if r[13] is None else bool(r[13]),  # type: ignore[arg-type]
            utc(r[14]), r[15], r[16],
        )
        for r in rows
    ]


@dataclass(frozen=True)
class DayAggregate:
    """One (config version, study day): decisions, rewards, sums of steps and propensity stats."""

    version: int
    day: int
    decisions: int
    rewards: int
    steps_sum: float
    steps_sq: float
    min_propensity: float
    mean_propensity: float


def _steps() -> Any:
    return sql_cast(_dec.c.steps, Float)


def day_aggregates(session: Connection, experiment_id: int) -> list[DayAggregate]:
    rows = session.execute(
        select(
            _dec.c.config_version, _dec.c.day, func.count(), func.count(_dec.c.steps),
            func.coalesce(func.sum(_steps()), 0.0), func.coalesce(func.sum(_steps() * _steps()), 0.0),
            func.min(_dec.c.propensity), func.avg(_dec.c.propensity),
        )
        .where(_scope(experiment_id))
        .group_by(_dec.c.config_version, _dec.c.day)
        .order_by(_dec.c.config_version, _dec.c.day)
    ).all()
    return [
        DayAggregate(int(r[0]), int(r[1]), int(r[2]), int(r[3]), float(r[4]), float(r[5]), float(r[6]), float(r[7]))
        for r in rows
    ]


@dataclass(frozen=True)
class DayArmCount:
    version: int
    day: int
    arm_index: int
    decisions: int
    delivery_reports: int = 0  # decisions with a delivery report
    delivered: int = 0  # of which delivered


def _delivered_count() -> Any:
    return func.coalesce(func.sum(case((_dec.c.delivered.is_(True), 1), else_=0)), 0)


def day_arm_counts(session: Connection, experiment_id: int) -> list[DayArmCount]:
    rows = session.execute(
        select(_dec.c.config_version, _dec.c.day, _dec.c.arm_index, func.count(), func.count(_dec.c.delivered),
               _delivered_count())
        .where(_scope(experiment_id))
        .group_by(_dec.c.config_version, _dec.c.day, _dec.c.arm_index)
    ).all()
    return [DayArmCount(int(r[0]), int(r[1]), int(r[2]), int(r[3]), int(r[4]), int(r[5])) for r in rows]


@dataclass(frozen=True)
class ArmTotals:
    arm_index: int
    decisions: int
    rewards: int
    steps_sum: float
    steps_sq: float
    delivery_reports: int = 0
    delivered: int = 0


def arm_totals(session: Connection, experiment_id: int) -> tuple[list[ArmTotals], int]:
    """Per arm index over the whole experiment, and the number of players with a decision."""
    rows = session.execute(
        select(
            _dec.c.arm_index, func.count(), func.count(_dec.c.steps),
            func.coalesce(func.sum(_steps()), 0.0), func.coalesce(func.sum(_steps() * _steps()), 0.0),
            func.count(_dec.c.delivered), _delivered_count(),
        )
        .where(_scope(experiment_id))
        .group_by(_dec.c.arm_index)
        .order_by(_dec.c.arm_index)
    ).all()
    players = session.execute(
        select(func.count(func.distinct(_dec.c.player_id))).where(_scope(experiment_id))
    ).scalar_one()
    return [ArmTotals(int(r[0]), int(r[1]), int(r[2]), float(r[3]), float(r[4]), int(r[5]), int(r[6]))
            for r in rows], int(players)


@dataclass(frozen=True)
class ContextGroups:
    """The decisions by stored context text: ``contexts[j]`` (None: none sent) and, per arm a < k,
    ``totals[j, 4 a: 4 a + 4]`` = (decisions, rewards, sum of steps, sum of squared steps)."""

    contexts: list[str | None]
    totals: npt.NDArray[np.float64]  # (groups, 4 k)


def context_groups(session: Connection, experiment_id: int, k: int) -> ContextGroups:
    """The experiment's decisions grouped by stored context, with per-arm totals for arm indices
    below ``k`` (the report by context level; the caller parses each distinct text once)."""
    cols: list[Any] = []
    for a in range(k):
        arm = _dec.c.arm_index == a
        cols += [
            func.coalesce(func.sum(case((arm, 1), else_=0)), 0),
            func.coalesce(func.sum(case((arm & _dec.c.steps.is_not(None), 1), else_=0)), 0),
            func.coalesce(func.sum(case((arm, _steps()), else_=0.0)), 0.0),
            func.coalesce(func.sum(case((arm, _steps() * _steps()), else_=0.0)), 0.0),
        ]
    rows = session.execute(select(_dec.c.context, *cols).where(_scope(experiment_id)).group_by(_dec.c.context)).all()
    totals = np.array([r[1:] for r in rows], dtype=np.float64).reshape(len(rows), 4 * k)
    return ContextGroups([r[0] for r in rows], totals)
