"""Off-policy evaluation of candidate policies on an experiment's logged decisions.

``load_log`` reads the decisions (streamed, in a read transaction) into the core's arrays;
``evaluate_candidates`` runs the core's estimators (``app.bandit.ope``) on them, outside any
transaction: CPU work, which the route runs in a worker thread.

A decision is evaluated when it has steps and a logged distribution (and, with ``version``, was
made with that version). Every rewarded decision, evaluated or not, is in the history the
targets fold, so leaving out a decision made before distributions were logged does not change
the histories of later ones.

A candidate with context features (docs/context.md) is computed at each decision in that
decision's stored context, each earlier observation folded with its own, all read under the
candidate's features as next-arm reads stored contexts (``app.services.context``): a value the
candidate's features do not accept, or a feature the decision had no value for, is missing.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import math
from dataclasses import dataclass

import numpy as np
from pydantic import ValidationError
from sqlalchemy import Connection

from app.bandit import BanditConfig, Policy, ope
from app.repositories import plans as plans_repo
from app.repositories import study as repo
from app.schemas.study import (
    Candidate,
    CandidateResult,
    Estimate,
    EvaluateRequest,
    EvaluateResponse,
    LoggedValue,
)
from app.services import experiments as experiments_service
from app.services.context import context_grid, stored_columns
from app.services.errors import Invalid, TooLarge
from app.services.experiments import VersionCache

__all__ = ["EvaluationInput", "evaluate_candidates", "load_log", "target_configs"]


@dataclass(frozen=True)
class EvaluationInput:
    experiment_id: int
    version: int | None
    arm_values: tuple[float, ...]
    history: ope.LoggedDecisions  # every rewarded decision is observed (the targets' histories)
    evaluated: ope.LoggedDecisions  # observed only where evaluated
    excluded: int
    planned: tuple[Planned, ...] = ()  # the decisions recorded from offline plans
    # the decisions' stored contexts (JSON text, None: none sent; empty: none has one) at their
    # (row, col) of the arrays, read under each contextual candidate's features
    contexts: tuple[str | None, ...] = ()
    row: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    col: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass(frozen=True)
class Planned:
    """A decision recorded from an offline plan, at (row, col) of the arrays: its basis is the
    history the plan saw plus the plan's earlier days without rewards, decided on study day ``day``
    among ``available`` (None: every arm); ``contexts``: the context values of each of those
    decisions (None: none), ``context`` the planned date's own."""

    row: int
    col: int
    arms: list[int]
    rewards: list[float]
    observed: list[bool]
    day: int
    available: list[bool] | None
    contexts: list[dict[str, object] | None] = dataclasses.field(default_factory=list)
    context: dict[str, object] | None = None


def target_configs(arm_values: tuple[float, ...], candidates: list[Candidate]) -> list[BanditConfig]:
    """The candidates as core configs with the experiment's arms; 422 naming the field if one
    does not validate with them (e.g. a floor above 1/K)."""
    out = []
    for i, c in enumerate(candidates):
        try:
            config = BanditConfig(
                arm_values=arm_values, strategy=c.strategy, oracle=c.oracle,
                forced_pulls=c.forced_pulls, min_propensity=c.min_propensity,
            )
        except ValidationError as exc:
            errors = [
                {"loc": ["body", "candidates", i, *(str(p) for p in e["loc"])], "msg": e["msg"], "type": e["type"]}
                for e in exc.errors()
            ]
            where = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors)
            raise Invalid(f"candidate {c.name!r} does not validate: {where}", code="validation_error",
                          title="Validation error", errors=errors) from None
        out.append(config)
    return out


def load_log(
    session: Connection, versions: VersionCache, experiment_id: int, body: EvaluateRequest, max_decisions: int
) -> EvaluationInput:
    """The experiment's decisions as arrays (404 unknown experiment or version, 413 too many)."""
    current = experiments_service.current_version(session, experiment_id)
    version = body.version or current
    compiled = versions.get(session, experiment_id, version)
    arm_values = tuple(a.value for a in compiled.config.arms)
    target_configs(arm_values, body.candidates)  # 422 before reading any decision
    total, _ = repo.count_decisions(session, experiment_id)
    if total > max_decisions:
        raise TooLarge(
            f"experiment {experiment_id} has {total} decisions; evaluate takes at most {max_decisions} "
            "(STRIDE_EVALUATE_MAX_DECISIONS)", code="evaluation_too_large",
            decisions=total, max_decisions=max_decisions,
        )
    k = len(arm_values)
    pid = np.empty(total, np.int64)
    day = np.empty(total, np.int64)
    arm = np.empty(total, np.int64)
    steps = np.empty(total)
    prop = np.empty(total)
    ver = np.empty(total, np.int64)
    probs = np.full((total, k), np.nan)
    avail = np.ones((total, k), dtype=bool)
    undelivered = np.zeros(total, dtype=bool)  # reported undelivered, under the rule "ignore"
    plan_ids: list[str | None] = [None] * total
    dates: list[dt.date | None] = [None] * total
    contexts: list[str | None] = [None] * total
    ignore = compiled.config.undelivered == "ignore"
    n = 0
    for part in repo.evaluation_rows(session, experiment_id):
        m = len(part)
        if n + m > total:  # decisions made after the count: left for the next evaluation
            part, m = part[: total - n], total - n
        cols = list(zip(*part, strict=True))
        pid[n:n + m], day[n:n + m], arm[n:n + m] = cols[0], cols[1], cols[2]
        steps[n:n + m] = np.array(cols[3], dtype=float)  # None -> NaN
        prop[n:n + m], ver[n:n + m] = cols[4], cols[6]
        _fill_probabilities(probs[n:n + m], cols[5])
        _fill_available(avail[n:n + m], cols[7])
        if ignore:
            undelivered[n:n + m] = [v is not None and not v for v in cols[8]]
        plan_ids[n:n + m], dates[n:n + m], contexts[n:n + m] = cols[9], cols[10], cols[11]
        n += m
    data = _arrays(experiment_id, body.version, arm_values, pid[:n], day[:n], arm[:n], steps[:n],
                   prop[:n], ver[:n], probs[:n], avail[:n], undelivered[:n])
    if any(c is not None for c in contexts[:n]):
        data = dataclasses.replace(data, contexts=tuple(contexts[:n]))
    if any(p is not None for p in plan_ids[:n]):
        data = dataclasses.replace(data, planned=_planned(session, pid[:n], day[:n], plan_ids[:n], dates[:n], k))
    return data


def _planned(session: Connection, pid: np.ndarray, day: np.ndarray, plan_ids: list[str | None],
             dates: list[dt.date | None], k: int) -> tuple[Planned, ...]:
    """Each planned decision's basis (rows ordered by player and day, as ``_arrays`` lays them out)."""
    plans = plans_repo.many(session, [p for p in plan_ids if p is not None])
    _, row = np.unique(pid, return_inverse=True)
    out = []
    for j, (plan_id, date) in enumerate(zip(plan_ids, dates, strict=True)):
        plan = plans.get(plan_id) if plan_id is not None else None
        offset = None if plan is None or date is None else plan.offset(date)
        if plan is None or offset is None:
            continue
        basis = plan.basis
        mask = None if plan.available_arms is None else [a in plan.available_arms for a in range(k)]
        before = list(basis.get("contexts") or [None] * len(basis["arms"]))
        out.append(Planned(
            int(row[j]), int(day[j]) - 1,
            [int(a) for a in basis["arms"]] + [int(e["arm"]) for e in plan.entries[:offset]],
            [float(x) for x in basis["rewards"]] + [0.0] * offset,
            [bool(x) for x in basis["observed"]] + [False] * offset,
            plan.first_day + offset, mask,
            before + [e.get("context") for e in plan.entries[:offset]], plan.entries[offset].get("context"),
        ))
    return tuple(out)


def _fill_available(out: np.ndarray, texts: tuple[str | None, ...]) -> None:
    """The rows' available-arm JSON lists (indices) into the boolean ``out`` (rows, K), which is
    all True where a row has none (every arm); indices beyond K are not the target's arms."""
    k = out.shape[1]
    for j, text in enumerate(texts):
        if text is not None:
            out[j] = False
            out[j, [i for i in json.loads(text) if i < k]] = True


def _fill_probabilities(out: np.ndarray, texts: tuple[str | None, ...]) -> None:
    """The rows' JSON lists into ``out`` (rows, K), parsed in one call per batch; a list shorter
    than K (arms appended later had no probability then) is padded with 0, a missing one stays NaN."""
    k = out.shape[1]
    rows = [j for j, t in enumerate(texts) if t is not None]
    if not rows:
        return
    lists = json.loads("[" + ",".join(texts[j] for j in rows) + "]")  # type: ignore[misc]
    if all(len(p) == k for p in lists):
        out[rows] = np.array(lists, dtype=float)
        return
    for j, p in zip(rows, lists, strict=True):
        out[j] = 0.0
        out[j, :min(k, len(p))] = p[:k]


def _arrays(
    experiment_id: int, version: int | None, arm_values: tuple[float, ...], pid: np.ndarray, day: np.ndarray,
    arm: np.ndarray, steps: np.ndarray, prop: np.ndarray, ver: np.ndarray, probs: np.ndarray,
    avail: np.ndarray | None = None, undelivered: np.ndarray | None = None,
) -> EvaluationInput:
    """Rows (ordered by player and day, days 1..n without gaps) into (players, T) arrays."""
    k = len(arm_values)
    _, row = np.unique(pid, return_inverse=True)
    players = int(row.max()) + 1 if row.size else 0
    horizon = int(day.max()) if day.size else 0
    shape = (players, horizon)
    col = day - 1
    # An arm the target's arms do not have (appended after ``version``) cannot be in its histories.
    known = arm < k
    rewarded = ~np.isnan(steps) & known
    has_probs = ~np.isnan(probs).any(axis=1)
    evaluated = rewarded & has_probs & (ver == version if version is not None else True)

    def grid(values: np.ndarray, fill: float | bool | int, dtype: type) -> np.ndarray:
        out: np.ndarray = np.full(shape, fill, dtype=dtype)
        out[row, col] = values
        return out

    valid = grid(np.ones(len(day), bool), False, bool)
    arms = grid(np.where(known, arm, 0), 0, np.int64)
    rewards = grid(np.nan_to_num(steps), 0.0, np.float64)
    propensity = grid(np.where(evaluated, prop, 1.0), 1.0, np.float64)
    full = np.full((*shape, k), np.nan)
    full[row, col] = probs
    available = None
    if avail is not None and not avail.all():
        available = np.ones((*shape, k), dtype=bool)
        available[row, col] = avail
    # The histories fold rewards as the experiment's rule does: "ignore" leaves undelivered ones out.
    learnt = rewarded if undelivered is None else rewarded & ~undelivered
    history = ope.LoggedDecisions(arms, rewards, grid(learnt, False, bool), propensity, full, valid, available)
    subset = ope.LoggedDecisions(arms, rewards, grid(evaluated, False, bool), propensity, full, valid, available)
    excluded = int((rewarded & ~has_probs & (ver == version if version is not None else True)).sum())
    return EvaluationInput(experiment_id, version, arm_values, history, subset, excluded,
                           row=row.astype(np.int64), col=col.astype(np.int64))


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _estimate(value: ope.Interval | None) -> Estimate:
    if value is None:
        return Estimate(estimate=None, se=None, ci95=None)
    se = _finite(value.se)
    ci = (value.ci95[0], value.ci95[1]) if se is not None else None
    return Estimate(estimate=_finite(value.estimate), se=se, ci95=ci)


def _on_plan_bases(config: BanditConfig, view: ope.TargetView, planned: tuple[Planned, ...]) -> ope.TargetView:
    """The target's distribution at each planned decision computed on the decision's own basis
    (the history its plan saw, ``Planned``), as the logging distribution was; the direct model
    stays the one from the history before the decision."""
    if not planned:
        return view
    policy = Policy(config)
    probabilities = view.probabilities.copy()
    halves = [0.5] * policy.n_arms  # a sampling target's draws: its arm is not used here
    for p in planned:
        if policy.contextual:
            state = policy.fold_one(p.arms, p.rewards, p.observed, [stored_columns(policy, c) for c in p.contexts])
            today = stored_columns(policy, p.context)
        else:
            state, today = policy.fold_one(p.arms, p.rewards, p.observed), None
        probabilities[p.row, p.col] = policy.decide_one(state, p.day, 0.0, 0.0, halves, available=p.available,
                                                        context=today).probabilities
    return ope.TargetView(probabilities, view.model)


def _context(config: BanditConfig, data: EvaluationInput) -> np.ndarray | None:
    """Every position's stored context under the candidate's features (None: it has none)."""
    policy = Policy(config)
    if not policy.context_columns:
        return None
    return context_grid(policy, data.contexts, data.row, data.col, data.history.arms.shape)


def evaluate_candidates(data: EvaluationInput, candidates: list[Candidate]) -> EvaluateResponse:
    """Each candidate on the loaded log: its distributions and direct model from the full
    histories, the estimates over the evaluated decisions."""
    configs = target_configs(data.arm_values, candidates)
    results, logged, decisions, players = [], LoggedValue(mean_steps=None, se=None), 0, 0
    for cand, config in zip(candidates, configs, strict=True):
        if data.evaluated.used.any():
            view = ope.target_view(config, data.history, context=_context(config, data))
            view = _on_plan_bases(config, view, data.planned)
            ev = ope.summarise(ope.player_sums(data.evaluated, view))
        else:
            ev = ope.summarise(ope.PlayerSums(*(np.zeros(0) for _ in range(8))))
        decisions, players = ev.decisions, ev.players
        if ev.logged is not None:
            logged = LoggedValue(mean_steps=_finite(ev.logged.estimate), se=_finite(ev.logged.se))
        results.append(CandidateResult(
            name=cand.name, ips=_estimate(ev.ips), snips=_estimate(ev.snips), dr=_estimate(ev.dr),
            dm=_estimate(ev.dm), ess=ev.ess if ev.decisions else None, unsupported_share=ev.unsupported_share,
        ))
    return EvaluateResponse(
        experiment_id=data.experiment_id, version=data.version, decisions=decisions, players=players,
        excluded_without_probabilities=data.excluded, logged=logged, candidates=results,
    )
