"""Players and their decision log."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, bindparam, delete, exists, func, literal_column, select, update

from app.db.models import Decision, Plan, Player, VoidedDecision
from app.db.prepared import Prepared
from app.repositories._util import BACKENDS, insert_ignoring_conflicts, insert_ignoring_conflicts_for, utc
from app.repositories.log import _EMPTY_LOG, LogRow, PlayerLog

__all__ = [
    "DecisionRow",
    "LogRow",
    "PlayerLog",
    "PlayerRow",
    "arm_stats",
    "decision_by_date",
    "decision_for_player",
    "delete_player",
    "ensure_player",
    "get_player",
    "history_page",
    "insert_decision",
    "insert_player",
    "log",
    "player_log",
    "recent_decisions",
    "replace_steps",
    "set_steps_if_unset",
]

_pl = cast(Table, Player.__table__)
_dec = cast(Table, Decision.__table__)
_void = cast(Table, VoidedDecision.__table__)
_plan = cast(Table, Plan.__table__)


@dataclass(frozen=True)
class PlayerRow:
    id: int
    external_id: str
    experiment_id: int
    created_at: dt.datetime


@dataclass(frozen=True)
class DecisionRow:
    id: str
    player_id: int
    day: int
    date: dt.date
    arm_index: int
    propensity: float
    forced: bool
    config_version: int
    steps: int | None
    created_at: dt.datetime
    rewarded_at: dt.datetime | None
    probabilities: tuple[float, ...] | None = None  # None: made before the distribution was logged
    reason: str | None = None
    prior_snapshot_id: int | None = None  # the prior snapshot it was pooled with (None: none)
    available_arms: tuple[int, ...] | None = None  # the arms it was made among (None: all)
    delivered: bool | None = None  # None: not reported
    delivered_at: dt.datetime | None = None
    plan_id: str | None = None  # the offline plan it was recorded from (None: decided live)
    context: str | None = None  # JSON text of the day's context values (None: none sent)


_DECISION_COLUMNS = (
    _dec.c.id,
    _dec.c.player_id,
    _dec.c.day,
    _dec.c.date,
    _dec.c.arm_index,
    _dec.c.propensity,
    _dec.c.forced,
    _dec.c.config_version,
    _dec.c.steps,
    _dec.c.created_at,
    _dec.c.rewarded_at,
    _dec.c.probabilities,
    _dec.c.reason,
    _dec.c.prior_snapshot_id,
    _dec.c.available_arms,
    _dec.c.delivered,
    _dec.c.delivered_at,
    _dec.c.plan_id,
    _dec.c.context,
)


def _decision(row: Any) -> DecisionRow:
    return DecisionRow(
        row.id,
        row.player_id,
        row.day,
        row.date,
        row.arm_index,
        row.propensity,
        bool(row.forced),
        row.config_version,
        row.steps,
        utc(row.created_at),
        utc(row.rewarded_at),  # type: ignore[arg-type]
        None if row.probabilities is None else tuple(row.probabilities),
        row.reason,
        row.prior_snapshot_id,
        None if row.available_arms is None else tuple(row.available_arms),
        None if row.delivered is None else bool(row.delivered),
        utc(row.delivered_at),
        row.plan_id,
        row.context,
    )


def _player_id_query(experiment_id: int, external_id: str) -> Any:
    return select(_pl.c.id).where((_pl.c.experiment_id == experiment_id) & (_pl.c.external_id == external_id))


def get_player(session: Connection, experiment_id: int, external_id: str) -> PlayerRow | None:
    row = session.execute(
        select(_pl.c.id, _pl.c.created_at).where(
            (_pl.c.experiment_id == experiment_id) & (_pl.c.external_id == external_id)
        )
    ).first()
    if row is None:
        return None
    return PlayerRow(row.id, external_id, experiment_id, utc(row.created_at))  # type: ignore[arg-type]


def ensure_player(session: Connection, experiment_id: int, external_id: str, now: dt.datetime) -> int:
    """The player's id, creating the player if needed (race-free: ON CONFLICT DO NOTHING)."""
    found = session.execute(_player_id_query(experiment_id, external_id)).scalar()
    if found is not None:
        return int(found)
    session.execute(
        insert_ignoring_conflicts(session, _pl).values(
            experiment_id=experiment_id, external_id=external_id, created_at=now
        )
    )
    return int(session.execute(_player_id_query(experiment_id, external_id)).scalar_one())


def delete_player(session: Connection, player_id: int) -> None:
    session.execute(delete(_plan).where(_plan.c.player_id == player_id))
    session.execute(delete(_void).where(_void.c.player_id == player_id))
    session.execute(delete(_dec).where(_dec.c.player_id == player_id))
    session.execute(delete(_pl).where(_pl.c.id == player_id))


_PLAYER_LOG = (
    select(_pl.c.id, _dec.c.day, _dec.c.date, _dec.c.arm_index, _dec.c.steps, _dec.c.id, _dec.c.delivered,
           _dec.c.context)
    .select_from(_pl.outerjoin(_dec, _dec.c.player_id == _pl.c.id))
    .where(
        (_pl.c.experiment_id == bindparam("experiment_id")) & (_pl.c.external_id == bindparam("external_id"))
    )
    .order_by(_dec.c.day)
)


_PLAYER_LOG_HOT = Prepared(_PLAYER_LOG)


def player_log(session: Connection, experiment_id: int, external_id: str) -> tuple[int | None, PlayerLog]:
    """The player's id (None if unknown) and decisions ordered by study day, in one query."""
    rows, procs = _PLAYER_LOG_HOT.raw_rows(session, {"experiment_id": experiment_id, "external_id": external_id})
    if not rows:
        return None, _EMPTY_LOG
    if rows[0][1] is None:  # the outer join's one row of a player without decisions
        return rows[0][0], _EMPTY_LOG
    _, days, dates, arms, steps, ids, delivered, contexts = zip(*rows, strict=True)
    return rows[0][0], PlayerLog(
        _converted(days, procs[1]), dates, _converted(arms, procs[3]), _converted(steps, procs[4]), procs[2], ids,
        _delivered(delivered, procs[6]), _contexts(contexts),
    )


def _contexts(values: Sequence[str | None]) -> Sequence[str | None]:
    """The context column; empty when no decision has one (every experiment without context)."""
    return () if all(v is None for v in values) else values


def _delivered(values: Sequence[Any], proc: Any) -> Sequence[bool | None]:
    """The delivered column; empty when no decision has a report (the common case)."""
    if all(v is None for v in values):
        return ()
    return [None if v is None else bool(v if proc is None else proc(v)) for v in values]


def _converted(values: Sequence[Any], proc: Any) -> Sequence[Any]:
    """A column through its result processor (the integer columns have none on either backend)."""
    return values if proc is None else [None if v is None else proc(v) for v in values]


def insert_player(session: Connection, experiment_id: int, external_id: str, now: dt.datetime) -> int:
    """Create the player unless it exists (ON CONFLICT DO NOTHING: concurrent creators agree)."""
    session.execute(
        insert_ignoring_conflicts(session, _pl).values(
            experiment_id=experiment_id, external_id=external_id, created_at=now
        )
    )
    return int(session.execute(_player_id_query(experiment_id, external_id)).scalar_one())


def log(session: Connection, player_id: int) -> PlayerLog:
    """The player's decisions ordered by study day."""
    rows = session.execute(
        select(_dec.c.day, _dec.c.date, _dec.c.arm_index, _dec.c.steps, _dec.c.id, _dec.c.delivered, _dec.c.context)
        .where(_dec.c.player_id == player_id)
        .order_by(_dec.c.day)
    ).all()
    if not rows:
        return _EMPTY_LOG
    days, dates, arms, steps, ids, delivered, contexts = zip(*rows, strict=True)
    return PlayerLog(days, dates, arms, steps, ids=ids, delivered=_delivered(delivered, None),
                     contexts=_contexts(contexts))


def lock_player(session: Connection, player_id: int) -> None:
    """Hold the player's row until the transaction ends, so its decisions are made one at a time.

    PostgreSQL only: SQLite transactions on this service are already serialized (BEGIN IMMEDIATE).
    Under READ COMMITTED, statements after the lock see everything committed before it.
    ``FOR NO KEY UPDATE``, not ``FOR UPDATE``: the latter conflicts with the ``FOR KEY SHARE``
    lock a decision insert's foreign-key check takes on this row, which deadlocks a lock holder
    waiting on another transaction's pending insert of the same day (seen in the 16-date burst).
    """
    if session.dialect.name == "postgresql":
        session.execute(select(_pl.c.id).where(_pl.c.id == player_id).with_for_update(key_share=True))


def decision_by_date(session: Connection, player_id: int, date: dt.date) -> DecisionRow | None:
    row = session.execute(
        select(*_DECISION_COLUMNS).where((_dec.c.player_id == player_id) & (_dec.c.date == date))
    ).first()
    return _decision(row) if row else None


# The new row's values, inserted only if the decision the log ended with is still the previous
# day (or day is 1), with that row locked FOR KEY SHARE on PostgreSQL. A void deletes the latest
# decision; this keeps a decision computed from the log before a void from landing after it (the
# void's DELETE waits for this transaction and then sees the new day; or this waits for the void
# and then finds that decision gone). Only the latest decision can be voided and ids never come
# back, so the last id standing means the whole log is the one read. SQLite ignores the lock:
# its write transactions are serialized.
_NEW_VALUES = {c.name: bindparam(c.name, type_=c.type) for c in _dec.c}
_PREVIOUS_ID = bindparam("previous_id", type_=_dec.c.id.type)
_PREVIOUS_DAY: Any = (
    select(literal_column("1"))
    .select_from(_dec)
    .where(
        (_dec.c.player_id == _NEW_VALUES["player_id"])
        & (_dec.c.day == _NEW_VALUES["day"] - literal_column("1"))
        & (_PREVIOUS_ID.is_(None) | (_dec.c.id == _PREVIOUS_ID))
    )
    .with_for_update(read=True, key_share=True)
)
_NEW_DECISION = select(*_NEW_VALUES.values()).where(
    (_NEW_VALUES["day"] == literal_column("1")) | exists(_PREVIOUS_DAY)
)
_INSERT_DECISION = {
    name: Prepared(
        insert_ignoring_conflicts_for(name, _dec).from_select(list(_NEW_VALUES), _NEW_DECISION).returning(_dec.c.id)
    )
    for name in BACKENDS
}


def insert_decision(session: Connection, row: DecisionRow, previous_id: str | None = None) -> bool:
    """Insert unless (player, day) or (player, date) exists, or day - 1 does not or is not
    ``previous_id`` (if given; a concurrent void); True if this call inserted it.

    ``INSERT ... SELECT ... ON CONFLICT DO NOTHING RETURNING id``: no row comes back when the
    conflict clause or the condition skipped the insert (rowcount is not reliable for it on
    every driver).
    """
    stmt = _INSERT_DECISION.get(session.dialect.name)
    if stmt is None:
        raise NotImplementedError(f"unsupported database backend {session.dialect.name!r}")
    return bool(
        stmt.rows(
            session,
            {
                "id": row.id,
                "player_id": row.player_id,
                "day": row.day,
                "date": row.date,
                "arm_index": row.arm_index,
                "propensity": row.propensity,
                "forced": row.forced,
                "config_version": row.config_version,
                "steps": None,
                "created_at": row.created_at,
                "rewarded_at": None,
                "probabilities": None if row.probabilities is None else list(row.probabilities),
                "reason": row.reason,
                "prior_snapshot_id": row.prior_snapshot_id,
                "available_arms": None if row.available_arms is None else list(row.available_arms),
                "delivered": None,
                "delivered_at": None,
                "plan_id": row.plan_id,
                "context": row.context,
                "previous_id": previous_id,
            },
        )
    )


def _player_scope(experiment_id: Any, external_id: Any) -> Any:
    return _dec.c.player_id == _player_id_query(experiment_id, external_id).scalar_subquery()


_SCOPE = _player_scope(bindparam("experiment_id"), bindparam("external_id"))
_DECISION_FOR_PLAYER = select(*_DECISION_COLUMNS).where((_dec.c.id == bindparam("decision_id")) & _SCOPE)
_SET_STEPS = (
    update(_dec)
    .where((_dec.c.id == bindparam("decision_id")) & _dec.c.steps.is_(None) & _SCOPE)
    .values(steps=bindparam("new_steps"), rewarded_at=bindparam("now"))
)
_SET_STEPS_HOT = Prepared(_SET_STEPS)


def decision_for_player(
    session: Connection, experiment_id: int, external_id: str, decision_id: str
) -> DecisionRow | None:
    row = session.execute(
        _DECISION_FOR_PLAYER,
        {"decision_id": decision_id, "experiment_id": experiment_id, "external_id": external_id},
    ).first()
    return _decision(row) if row else None


def set_steps_if_unset(
    session: Connection, experiment_id: int, external_id: str, decision_id: str, steps: int, now: dt.datetime
) -> bool:
    """Attach steps to a decision of this player that has none yet; True if this call did."""
    count = _SET_STEPS_HOT.rowcount(
        session,
        {
            "decision_id": decision_id,
            "experiment_id": experiment_id,
            "external_id": external_id,
            "new_steps": steps,
            "now": now,
        },
    )
    return count == 1


def replace_steps(session: Connection, decision_id: str, steps: int, now: dt.datetime) -> None:
    session.execute(update(_dec).where(_dec.c.id == decision_id).values(steps=steps, rewarded_at=now))


def history_page(session: Connection, player_id: int, after_day: int, limit: int) -> list[DecisionRow]:
    rows = session.execute(
        select(*_DECISION_COLUMNS)
        .where((_dec.c.player_id == player_id) & (_dec.c.day > after_day))
        .order_by(_dec.c.day)
        .limit(limit)
    ).all()
    return [_decision(r) for r in rows]


def recent_decisions(session: Connection, player_id: int, limit: int) -> list[DecisionRow]:
    rows = session.execute(
        select(*_DECISION_COLUMNS)
        .where(_dec.c.player_id == player_id)
        .order_by(_dec.c.day.desc())
        .limit(limit)
    ).all()
    return [_decision(r) for r in rows]


def arm_stats(session: Connection, player_id: int) -> dict[int, tuple[int, int, float | None]]:
    """Per arm index: (pulls, rewarded pulls, mean steps of the rewarded ones)."""
    rows = session.execute(
        select(_dec.c.arm_index, func.count(), func.count(_dec.c.steps), func.avg(_dec.c.steps))
        .where(_dec.c.player_id == player_id)
        .group_by(_dec.c.arm_index)
    ).all()
    return {int(r[0]): (int(r[1]), int(r[2]), None if r[3] is None else float(r[3])) for r in rows}
