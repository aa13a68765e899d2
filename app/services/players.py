"""Decisions, rewards and players: the per-request work behind /players/...

A decision for study day t is computed from the player's log (all earlier decisions ordered by
day, with the steps posted so far), folded into the oracle's state by the core exactly as the
simulation engine does. Nothing else is kept, so late rewards are used from the next decision on.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import uuid
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Connection

from app.bandit import player_key
from app.bandit.pooling import PriorBatch
from app.repositories import deliveries
from app.repositories import players as repo
from app.repositories.players import DecisionRow, PlayerLog
from app.schemas.players import (
    ArmRef,
    ArmStats,
    DecisionOut,
    DeliveryOut,
    HistoryPage,
    PlayerSummary,
    RewardOut,
)
from app.services import experiments as experiments_service
from app.services.context import context_text, contexts_of
from app.services.dates import DateWindow
from app.services.errors import Conflict, Invalid, NotFound
from app.services.experiments import CompiledVersion, VersionCache
from app.services.priors import PriorCache

__all__ = [
    "Delivery",
    "NextArm",
    "Reward",
    "available_indices",
    "basis_of",
    "compute_decision",

    "delete_player",
    "history",
    "next_arm",
    "post_delivery",
    "post_reward",
    "summary",
]

_LOG = logging.getLogger(__name__)

# The prior cache of callers that pass none (tools, tests); the app passes its own.
_PRIORS = PriorCache()

# Retries when a concurrent request for another date of the same player took day t first.
_MAX_ATTEMPTS = 5


@dataclass(frozen=True)
class NextArm:
    decision: DecisionOut
    created: bool
    experiment_id: int


@dataclass(frozen=True)
class Reward:
    reward: RewardOut
    created: bool
    experiment_id: int


@dataclass(frozen=True)
class Computed:
    arm: int
    propensity: float
    forced: bool
    probabilities: tuple[float, ...]
    reason: str


def compute_decision(
    compiled: CompiledVersion, player_id: str, log: PlayerLog, prior: PriorBatch | None = None,
    available: tuple[int, ...] | None = None, context: dict[str, Any] | None = None,
) -> Computed:
    """The core's decision for day ``len(log) + 1`` given the player's log (ordered by day) and,
    with pooling, the prior of the snapshot in use (None: unpooled), among the arm indices
    ``available`` (None: all; the core's ``available`` mask).

    Uses the core's single-player path (``Policy.fold_one``, ``Policy.draws_one``,
    ``Policy.decide_one``): bit for bit the batch path's decision for this player (pinned by
    tests/core/test_single_player.py), without numpy's per-call overhead on a batch of one. With
    the experiment's ``undelivered: ignore``, a reward of a decision reported undelivered is
    folded as unobserved. ``context``: today's validated context values (``context_text``), for
    an experiment whose oracle is contextual (docs/context.md); each earlier decision's stored
    context is its observation's.
    """
    policy = compiled.policy
    today: list[float] | None = None
    if policy.contextual:
        state = policy.fold_one(*basis_of(compiled, log), contexts_of(compiled, log))
        today = policy.encode_context(context)
    else:
        state = policy.fold_one(*basis_of(compiled, log))
    day = len(log) + 1
    mask = None if available is None else [a in available for a in range(policy.n_arms)]
    d = policy.decide_one(state, day, *policy.draws_one(player_key(compiled.config.seed, player_id), day),
                          prior=prior, available=mask, context=today)
    return Computed(d.arm, d.propensity, d.forced, d.probabilities, d.reason)


def basis_of(compiled: CompiledVersion, log: PlayerLog) -> tuple[list[int], list[float], list[bool]]:
    """The history the core folds from the log: (arms, rewards, observed); a missing reward, and
    with the experiment's ``undelivered: ignore`` one of a decision reported undelivered, is
    unobserved (its reward 0.0)."""
    steps = log.steps
    observed = [s is not None for s in steps]
    if log.delivered and compiled.config.undelivered == "ignore":
        observed = [o and d is not False for o, d in zip(observed, log.delivered, strict=True)]
    return list(log.arms), [0.0 if s is None else float(s) for s in steps], observed


def available_indices(compiled: CompiledVersion, names: list[str] | None) -> tuple[int, ...] | None:
    """The arm indices of ``names`` in index order (None: every arm); 422 unknown_arm for a name
    the version does not have (before anything is written). All arms named is None: the same
    decision as without the field."""
    if names is None:
        return None
    index = {name: i for i, name in enumerate(compiled.arm_names)}
    unknown = sorted({n for n in names if n not in index})
    if unknown:
        raise Invalid(f"unknown arm(s) {', '.join(map(repr, unknown))}; the experiment's arms are "
                      f"{', '.join(map(repr, compiled.arm_names))}", code="unknown_arm", unknown_arms=unknown)
    chosen = tuple(sorted({index[n] for n in names}))
    if len(chosen) == len(compiled.arm_names):
        return None
    floor = compiled.config.min_propensity
    if floor > 1.0 / len(chosen):
        _LOG.warning("min_propensity %g > 1/%d available arms: lowered to 1/%d for this decision (experiment %d)",
                     floor, len(chosen), len(chosen), compiled.experiment_id)
    return chosen


def _arm_name(compiled: CompiledVersion, index: int) -> str:
    return compiled.arm_names[index] if index < len(compiled.arm_names) else f"arm {index}"


def _out(row: DecisionRow, player_id: str, compiled: CompiledVersion) -> DecisionOut:
    return DecisionOut(
        decision_id=row.id,
        player_id=player_id,
        arm=ArmRef(index=row.arm_index, name=_arm_name(compiled, row.arm_index)),
        day=row.day,
        date=row.date,
        propensity=row.propensity,
        probabilities=None if row.probabilities is None else list(row.probabilities),
        reason=row.reason,
        forced=row.forced,
        config_version=row.config_version,
        prior_snapshot_id=row.prior_snapshot_id,
        available_arms=None if row.available_arms is None else [_arm_name(compiled, i) for i in row.available_arms],
        plan_id=row.plan_id,
        delivered=row.delivered,
        delivered_at=row.delivered_at,
        steps=row.steps,
        created_at=row.created_at,
        rewarded_at=row.rewarded_at,
        context=None if row.context is None else json.loads(row.context),
    )


def _decision_out(
    session: Connection, versions: VersionCache, experiment_id: int, row: DecisionRow, player_id: str
) -> DecisionOut:
    return _out(row, player_id, versions.get(session, experiment_id, row.config_version))


def next_arm(
    session: Connection,
    versions: VersionCache,
    experiment_id: int,
    current_version: int,
    player_id: str,
    date: dt.date,
    now: dt.datetime,
    window: DateWindow | None = None,
    priors: PriorCache | None = None,
    available_arms: list[str] | None = None,
    plan_id: str | None = None,
    context: dict[str, Any] | None = None,
) -> NextArm:
    """Get or create the player's decision for ``date`` (idempotent per player and date).

    ``current_version`` is the experiment's version read in this transaction; a new decision
    uses it, an existing one keeps its own. ``window``: the dates accepted for a new decision
    (None: all); a date already decided is answered whatever the window, so retries keep working.
    With pooling in the version, the decision uses the version's latest prior snapshot (one
    indexed lookup; ``priors`` caches the parsed prior) and records its id. ``available_arms``: the
    names of the arms a new decision is made among (None: all; ``available_indices``), checked
    before anything is written. ``plan_id``: record that plan's decision for ``date`` instead
    (``app.services.plans.record``; a ``context`` then must equal the plan's for the date). ``context``: the day's context values, checked against the
    version's features before anything is written (``context_text``) and stored with a new decision.
    """
    if plan_id is not None:
        if available_arms is not None:
            raise Invalid("plan_id and available_arms are exclusive: a plan's decision uses the plan's own arms",
                          code="plan_with_available_arms")
        from app.services import plans  # it builds on this module

        return plans.record(session, versions, experiment_id, player_id, date, plan_id, now, context)
    available = None
    if available_arms is not None:
        available = available_indices(versions.get(session, experiment_id, current_version), available_arms)
    values, text = context_text(versions.get(session, experiment_id, current_version), context)
    pid, log = repo.player_log(session, experiment_id, player_id)
    if window is not None and date not in window and not _decided(log, date):
        raise window.refusal(date)  # before anything is written
    if pid is None:
        pid = repo.insert_player(session, experiment_id, player_id, now)
        log = repo.log(session, pid)  # empty unless a concurrent request created the player first
    for attempt in range(_MAX_ATTEMPTS):
        if attempt:
            log = repo.log(session, pid)
        latest = log.date(-1) if log else None
        if latest is not None and date <= latest:  # a date decided already, or refused
            if _decided(log, date):
                existing = repo.decision_by_date(session, pid, date)
                assert existing is not None
                return NextArm(
                    _decision_out(session, versions, experiment_id, existing, player_id), False, experiment_id
                )
            raise Conflict(
                f"date {date.isoformat()} is before the player's latest decision ({latest.isoformat()}, "
                f"day {log.days[-1]}); decisions are made in calendar order",
                code="date_before_latest",
                latest_date=latest.isoformat(),
                latest_day=log.days[-1],
            )
        compiled = versions.get(session, experiment_id, current_version)
        snapshot_id, prior = None, None
        if compiled.config.pooling is not None:
            snapshot_id, prior = (priors or _PRIORS).latest(session, compiled)
        computed = compute_decision(compiled, player_id, log, prior, available, values)
        row = DecisionRow(
            id="dec_" + uuid.uuid4().hex,
            player_id=pid,
            day=len(log) + 1,
            date=date,
            arm_index=computed.arm,
            propensity=computed.propensity,
            forced=computed.forced,
            config_version=compiled.version,
            steps=None,
            created_at=now,
            rewarded_at=None,
            probabilities=computed.probabilities,
            reason=computed.reason,
            prior_snapshot_id=snapshot_id,
            available_arms=available,
            context=text,
        )
        if repo.insert_decision(session, row, log.last_id):
            return NextArm(_out(row, player_id, compiled), True, experiment_id)
        # Lost a race: the winner for this date is the answer; a winner for another date took
        # this day, or a void took the log's last decision, so decide again on the new log.
        # From here on hold the player's row lock: the losers of a burst then decide one after
        # another instead of racing again (without it, 16 simultaneous dates for one new player
        # could exhaust the attempts).
        winner = repo.decision_by_date(session, pid, date)
        if winner is not None:
            return NextArm(
                _decision_out(session, versions, experiment_id, winner, player_id), False, experiment_id
            )
        repo.lock_player(session, pid)
    raise Conflict("too many concurrent decisions for this player; retry", code="concurrent_decision")


def _decided(log: PlayerLog, date: dt.date) -> bool:
    """Whether the player's log has a decision for ``date`` (dates are read only here)."""
    return any(log.date(i) == date for i in reversed(range(len(log))))


def post_reward(
    session: Connection,
    experiment_id: int,
    player_id: str,
    decision_id: str,
    steps: int,
    replace: bool,
    now: dt.datetime,
) -> Reward:
    """First write wins: stored (new), unchanged (same value), replaced (replace=True) or Conflict."""
    if repo.set_steps_if_unset(session, experiment_id, player_id, decision_id, steps, now):
        return Reward(
            RewardOut(decision_id=decision_id, steps=steps, status="stored", rewarded_at=now),
            True,
            experiment_id,
        )
    row = repo.decision_for_player(session, experiment_id, player_id, decision_id)
    if row is None:
        raise NotFound(f"player {player_id!r} has no decision {decision_id!r}", code="decision_not_found")
    assert row.steps is not None and row.rewarded_at is not None
    if row.steps == steps:
        return Reward(
            RewardOut(decision_id=decision_id, steps=steps, status="unchanged", rewarded_at=row.rewarded_at),
            False,
            experiment_id,
        )
    if not replace:
        raise Conflict(
            f'decision {decision_id} already has steps={row.steps}; send "replace": true to overwrite it',
            code="reward_conflict",
            stored_steps=row.steps,
        )
    repo.replace_steps(session, decision_id, steps, now)
    return Reward(
        RewardOut(decision_id=decision_id, steps=steps, status="replaced", rewarded_at=now),
        False,
        experiment_id,
    )


@dataclass(frozen=True)
class Delivery:
    delivery: DeliveryOut
    created: bool
    experiment_id: int


def post_delivery(
    session: Connection,
    experiment_id: int,
    player_id: str,
    decision_id: str,
    delivered: bool,
    at: dt.datetime | None,
    replace: bool,
    now: dt.datetime,
) -> Delivery:
    """First answer wins, as for rewards: stored (new), unchanged (the same ``delivered`` again; the
    first ``at`` is kept), replaced (replace=True) or Conflict (409 delivery_conflict)."""
    when = now if at is None else at.astimezone(dt.UTC)
    if deliveries.set_delivery_if_unset(session, experiment_id, player_id, decision_id, delivered, when):
        return Delivery(DeliveryOut(decision_id=decision_id, delivered=delivered, delivered_at=when,
                                    status="stored"), True, experiment_id)
    row = repo.decision_for_player(session, experiment_id, player_id, decision_id)
    if row is None:
        raise NotFound(f"player {player_id!r} has no decision {decision_id!r}", code="decision_not_found")
    assert row.delivered is not None and row.delivered_at is not None
    if row.delivered == delivered:
        return Delivery(DeliveryOut(decision_id=decision_id, delivered=delivered, delivered_at=row.delivered_at,
                                    status="unchanged"), False, experiment_id)
    if not replace:
        raise Conflict(
            f'decision {decision_id} is already reported delivered={str(row.delivered).lower()}; send '
            '"replace": true to overwrite it',
            code="delivery_conflict",
            stored_delivered=row.delivered,
        )
    deliveries.replace_delivery(session, decision_id, delivered, when)
    return Delivery(DeliveryOut(decision_id=decision_id, delivered=delivered, delivered_at=when, status="replaced"),
                    False, experiment_id)


def _player(session: Connection, experiment_id: int, player_id: str) -> repo.PlayerRow:
    row = repo.get_player(session, experiment_id, player_id)
    if row is None:
        raise NotFound(f"no player {player_id!r}", code="player_not_found")
    return row


def summary(
    session: Connection, versions: VersionCache, experiment_id: int, player_id: str, recent: int
) -> PlayerSummary:
    player = _player(session, experiment_id, player_id)
    rows = repo.recent_decisions(session, player.id, recent) if recent else []
    latest = repo.recent_decisions(session, player.id, 1)
    stats = repo.arm_stats(session, player.id)
    current = versions.get(
        session, experiment_id, experiments_service.current_version(session, experiment_id)
    )
    n_arms = max([len(current.arm_names), *(i + 1 for i in stats)])
    arms = []
    for i in range(n_arms):
        pulls, rewarded, mean = stats.get(i, (0, 0, None))
        arms.append(
            ArmStats(index=i, name=_arm_name(current, i), pulls=pulls, rewarded=rewarded, mean_steps=mean)
        )
    return PlayerSummary(
        player_id=player_id,
        experiment_id=experiment_id,
        created_at=player.created_at,
        decisions=sum(s[0] for s in stats.values()),
        rewarded=sum(s[1] for s in stats.values()),
        latest_day=latest[0].day if latest else None,
        latest_date=latest[0].date if latest else None,
        arms=arms,
        recent=[_decision_out(session, versions, experiment_id, r, player_id) for r in rows],
    )


def history(
    session: Connection, versions: VersionCache, experiment_id: int, player_id: str, after_day: int, limit: int
) -> HistoryPage:
    player = _player(session, experiment_id, player_id)
    rows = repo.history_page(session, player.id, after_day, limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return HistoryPage(
        items=[_decision_out(session, versions, experiment_id, r, player_id) for r in rows],
        next_after_day=rows[-1].day if more else None,
    )


def delete_player(session: Connection, experiment_id: int, player_id: str) -> None:
    """Erase the player and every decision and reward of theirs."""
    repo.delete_player(session, _player(session, experiment_id, player_id).id)
