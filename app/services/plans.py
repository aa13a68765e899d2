"""Offline plans: POST /players/{pid}/plan and next-arm's ``plan_id``.

A plan is computed by the core (``app.bandit.plans.plan_one``) from the player's log as it stands
(its basis: the arms, and the rewards as the experiment folds them), stored once and never
changed. When the backend comes back it records the decision it used for a date with next-arm
``{"date": d, "plan_id": X}``: that date's entry becomes the player's decision (reason ``plan``,
the plan's probabilities, ``plan_id``, the context the plan decided the date in), in date order,
idempotently.

With context features (docs/context.md) the request gives the context known in advance per date
(``contexts``); the plan decides each date in its own (a feature not given: missing), its basis
folded with each decision's stored context. The basis keeps those stored contexts
(``basis["contexts"]``) and each entry its date's (``entry["context"]``), so the evaluation can
recompute a planned decision from them.
"""

from __future__ import annotations

import datetime as dt
import uuid

from sqlalchemy import Connection

from app.bandit import player_key
from app.bandit.plans import plan_one
from app.repositories import plans as plans_repo
from app.repositories import players as repo
from app.repositories.plans import PlanRow
from app.repositories.players import DecisionRow, PlayerLog
from app.schemas.players import ArmRef, PlanDay, PlanOut
from app.services.context import checked, context_json, parsed, stored_columns
from app.services.dates import DateWindow
from app.services.errors import Conflict, Invalid, NotFound
from app.services.experiments import CompiledVersion, VersionCache
from app.services.players import NextArm, _arm_name, _decided, _out, available_indices, basis_of
from app.services.priors import PriorCache

__all__ = ["PLAN_REASON", "create_plan", "record"]

PLAN_REASON = "plan"  # the reason of a decision recorded from a plan
_MAX_ATTEMPTS = 5


def _plan_out(row: PlanRow, player_id: str, compiled: CompiledVersion) -> PlanOut:
    items = []
    for i, e in enumerate(row.entries):
        arm = int(e["arm"])
        items.append(PlanDay(
            date=row.start_date + dt.timedelta(days=i), day=row.first_day + i,
            arm=ArmRef(index=arm, name=_arm_name(compiled, arm)), propensity=e["probabilities"][arm],
            probabilities=e["probabilities"], reason=e["reason"], forced=e["forced"], context=e.get("context"),
        ))
    return PlanOut(
        plan_id=row.id, player_id=player_id, config_version=row.config_version, start_date=row.start_date,
        days=row.days, basis_decisions=len(row.basis["arms"]), basis_rewards=sum(row.basis["observed"]),
        available_arms=None if row.available_arms is None else [_arm_name(compiled, i) for i in row.available_arms],
        prior_snapshot_id=row.prior_snapshot_id, created_at=row.created_at, items=items,
    )


def create_plan(
    session: Connection, versions: VersionCache, experiment_id: int, current_version: int, player_id: str,
    start_date: dt.date, days: int, now: dt.datetime, window: DateWindow | None = None,
    priors: PriorCache | None = None, available_arms: list[str] | None = None,
    contexts: dict[dt.date, dict[str, object]] | None = None,
) -> PlanOut:
    """Compute and store the player's plan for ``days`` dates from ``start_date`` (creating the
    player on first use). Every date must be accepted for a new decision (422
    date_out_of_range) and after the player's latest decision (409 date_before_latest);
    ``contexts``: the context known in advance per date (``plan_contexts``)."""
    compiled = versions.get(session, experiment_id, current_version)
    available = None if available_arms is None else available_indices(compiled, available_arms)
    end = start_date + dt.timedelta(days=days - 1)
    known = plan_contexts(compiled, start_date, days, contexts)
    if window is not None:
        for d in (start_date, end):
            if d not in window:
                raise window.refusal(d)
    pid, log = repo.player_log(session, experiment_id, player_id)
    latest = log.date(-1) if log else None
    if latest is not None and start_date <= latest:
        raise Conflict(
            f"a plan starts after the player's latest decision ({latest.isoformat()}); {start_date.isoformat()} "
            "is not", code="date_before_latest", latest_date=latest.isoformat(), latest_day=log.days[-1],
        )
    if pid is None:
        pid = repo.insert_player(session, experiment_id, player_id, now)
        log = repo.log(session, pid)
    snapshot_id, prior = None, None
    if compiled.config.pooling is not None:
        snapshot_id, prior = (priors or _priors()).latest(session, compiled)
    arms, rewards, observed = basis_of(compiled, log)
    policy = compiled.policy
    mask = None if available is None else [a in available for a in range(policy.n_arms)]
    basis: dict[str, object] = {"arms": list(arms), "rewards": rewards, "observed": observed}
    history, ahead = None, None
    if policy.context_columns:
        stored = [parsed(t) for t in log.contexts] if log.contexts else [None] * len(log)
        basis["contexts"] = stored
        history = [stored_columns(policy, c) for c in stored]
        ahead = [stored_columns(policy, c) for c in known]
    planned = plan_one(policy, arms, rewards, observed, len(log) + 1, days,
                       player_key(compiled.config.seed, player_id), prior, mask, history, ahead)
    entries = []
    for made, ctx in zip(planned, known, strict=True):
        entry = {"arm": made.arm, "probabilities": list(made.probabilities), "reason": made.reason,
                 "forced": made.forced}
        if ctx is not None:
            entry["context"] = ctx
        entries.append(entry)
    row = PlanRow(
        "plan_" + uuid.uuid4().hex, pid, compiled.version, start_date, days, len(log) + 1, basis, entries,
        available, snapshot_id, now,
    )
    plans_repo.insert(session, row)
    return _plan_out(row, player_id, compiled)


def plan_contexts(compiled: CompiledVersion, start_date: dt.date, days: int,
                  contexts: dict[dt.date, dict[str, object]] | None) -> list[dict[str, object] | None]:
    """Each plan date's context values (None: none given), checked against the version's features
    before anything is written: 422 context_date_not_in_plan for a date outside the plan, 422
    invalid_context (with the ``date``) for values its features do not accept."""
    end = start_date + dt.timedelta(days=days - 1)
    given = contexts or {}
    outside = sorted(d for d in given if not start_date <= d <= end)
    if outside:
        raise Invalid(f"contexts given for date(s) outside the plan ({start_date.isoformat()} to {end.isoformat()}): "
                      f"{', '.join(d.isoformat() for d in outside)}", code="context_date_not_in_plan",
                      dates=[d.isoformat() for d in outside])
    out = []
    for i in range(days):
        date = start_date + dt.timedelta(days=i)
        out.append(checked(compiled, given.get(date), date=date.isoformat()) if date in given else None)
    return out


def _priors() -> PriorCache:
    from app.services import players

    return players._PRIORS


def record(
    session: Connection, versions: VersionCache, experiment_id: int, player_id: str, date: dt.date, plan_id: str,
    now: dt.datetime, context: dict[str, object] | None = None,
) -> NextArm:
    """Store plan ``plan_id``'s decision for ``date`` as the player's decision for it (see the
    module); 404 plan_not_found, 422 date_not_in_plan, 409 date_decided (the existing decision in
    the problem's ``decision``) or date_before_latest. ``context``: refused (422
    plan_with_context) unless it equals the context the plan decided the date in."""
    plan = plans_repo.get(session, experiment_id, player_id, plan_id)
    if plan is None:
        raise NotFound(f"player {player_id!r} has no plan {plan_id!r}", code="plan_not_found")
    i = plan.offset(date)
    end = plan.start_date + dt.timedelta(days=plan.days - 1)
    if i is None:
        raise Invalid(f"date {date.isoformat()} is not in plan {plan_id} ({plan.start_date.isoformat()} to "
                      f"{end.isoformat()})", code="date_not_in_plan", start_date=plan.start_date.isoformat(),
                      end_date=end.isoformat())
    compiled = versions.get(session, experiment_id, plan.config_version)
    entry = plan.entries[i]
    if context is not None and (checked(compiled, context) or None) != (entry.get("context") or None):
        raise Invalid(f"the context sent differs from the one plan {plan_id} decided {date.isoformat()} in "
                      f"({entry.get('context')}); a plan's decision keeps its plan's context", code="plan_with_context",
                      plan_context=entry.get("context"))
    for _ in range(_MAX_ATTEMPTS):
        log = repo.log(session, plan.player_id)
        if _decided(log, date):
            return _existing(session, versions, experiment_id, plan, player_id, date)
        latest = log.date(-1) if log else None
        if latest is not None and date < latest:
            raise Conflict(
                f"date {date.isoformat()} is before the player's latest decision ({latest.isoformat()}, day "
                f"{log.days[-1]}); decisions are recorded in calendar order", code="date_before_latest",
                latest_date=latest.isoformat(), latest_day=log.days[-1],
            )
        row = _row(plan, entry, log, date, now)
        if repo.insert_decision(session, row, log.last_id):
            return NextArm(_out(row, player_id, compiled), True, experiment_id)
        if repo.decision_by_date(session, plan.player_id, date) is not None:
            return _existing(session, versions, experiment_id, plan, player_id, date)
        repo.lock_player(session, plan.player_id)
    raise Conflict("too many concurrent decisions for this player; retry", code="concurrent_decision")


def _row(plan: PlanRow, entry: dict[str, object], log: PlayerLog, date: dt.date, now: dt.datetime) -> DecisionRow:
    probabilities = tuple(float(p) for p in entry["probabilities"])  # type: ignore[attr-defined]
    arm = int(entry["arm"])  # type: ignore[call-overload]
    context = entry.get("context")
    return DecisionRow(
        id="dec_" + uuid.uuid4().hex, player_id=plan.player_id, day=len(log) + 1, date=date, arm_index=arm,
        propensity=probabilities[arm], forced=bool(entry["forced"]), config_version=plan.config_version, steps=None,
        created_at=now, rewarded_at=None, probabilities=probabilities, reason=PLAN_REASON,
        prior_snapshot_id=plan.prior_snapshot_id, available_arms=plan.available_arms, plan_id=plan.id,
        context=None if context is None else context_json(context),  # type: ignore[arg-type]
    )


def _existing(session: Connection, versions: VersionCache, experiment_id: int, plan: PlanRow, player_id: str,
              date: dt.date) -> NextArm:
    existing = repo.decision_by_date(session, plan.player_id, date)
    assert existing is not None
    out = _out(existing, player_id, versions.get(session, experiment_id, existing.config_version))
    if existing.plan_id == plan.id:
        return NextArm(out, False, experiment_id)
    raise Conflict(
        f"date {date.isoformat()} already has a decision ({existing.id}, reason {existing.reason}) other than plan "
        f"{plan.id}'s", code="date_decided", decision=out.model_dump(mode="json"),
    )
