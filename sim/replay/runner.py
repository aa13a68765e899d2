"""Replaying one cell (simulator x strategy x exploration) through the live API, day by day.

For a cell: create an experiment with the admin key, get a client key, then for each calendar day
d = 1..horizon (date ``start + d - 1``) and each virtual player i (named ``str(i)``, the engine's
run id) ask next-arm, compute the reward the simulator gives for the chosen arm on that day, and
post it. Within a day all players run concurrently (bounded by the client's concurrency) in two
phases: every player's next-arm, then every reward. A player's own requests are sequential.

Everything sent and received is logged per player. Afterwards every player's history is read
back and must equal what was sent (``ReplayCheckError`` otherwise); every decision is also
recomputed with the core from exactly the rewards the service had when it was asked
(``core_check``: arm, propensity, every arm's probability and the reason), which holds with
faults too.

A contextual cell (its oracle declares context features, in a simulator with a context model,
sim/context.py): each next-arm sends the player's context of that study day
(``sim.context.features``, the declared features only), the service must answer it and store it
with the decision, and ``core_check`` recomputes from the stored contexts. A non-contextual cell
in such a simulator sends none; the rewards move with the context either way.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import secrets
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit import BanditConfig, Policy, RegressionOracleConfig
from app.bandit.pooling import Prior
from sim.context import DayContexts, features
from sim.engine import Cell, enrollment_starts
from sim.experiments import FORCED_PULLS
from sim.replay.client import ApiError, StrideClient
from sim.replay.faults import FaultPlan, Faults
from sim.simulators import ARM_NAMES, Simulator

__all__ = [
    "CellReplay",
    "ReplayCheckError",
    "SentDecision",
    "cell_label",
    "context_names",
    "experiment_body",
    "is_forced",
    "read_back",
    "replay_cell",
]

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

DEFAULT_START = dt.date(2026, 1, 1)
_MAX_REPORTED = 20


class ReplayCheckError(AssertionError):
    """The service's answers or stored history differ from what the client sent or expects."""

    def __init__(self, cell: str, problems: Sequence[str], total: int | None = None) -> None:
        self.cell = cell
        self.problems = list(problems)
        total = len(self.problems) if total is None else total
        shown = "\n  ".join(self.problems[:_MAX_REPORTED])
        more = f"\n  ... and {total - _MAX_REPORTED} more" if total > _MAX_REPORTED else ""
        super().__init__(f"replay check failed for {cell}: {total} difference(s)\n  {shown}{more}")


def is_forced(cell: Cell) -> bool:
    """The paper's "forced exploration" (four pulls per arm) versus one pull per arm."""
    return cell.config.forced_pulls == FORCED_PULLS[True]


def cell_label(cell: Cell) -> str:
    return f"{cell.simulator.name}/{cell.name}/{'forced' if is_forced(cell) else 'no-forced'}"


@dataclass
class SentDecision:
    """One decision as the client saw it, and the reward it sent for it."""

    calendar_day: int  # the player's own calendar day (its first day 1; the calendar's with one start)
    date: dt.date
    day: int
    decision_id: str
    arm: int
    propensity: float
    forced: bool
    config_version: int
    probabilities: tuple[float, ...] | None = None  # every arm's probability, as the service sent it
    reason: str | None = None
    steps: int | None = None  # the reward the simulator gave (sent or not)
    sent: bool = False  # whether it was posted (so the server must have it)
    known_before: tuple[bool, ...] = ()  # which earlier decisions' rewards were posted before it
    prior_snapshot_id: int | None = None  # the prior snapshot the service pooled it with
    # The field mode (sim.replay.field): the arms available (None: all), the delivery report, and
    # for a decision taken from a plan its id, study day and the number of decisions of its basis.
    available: tuple[bool, ...] | None = None
    delivered: bool | None = None
    plan_id: str | None = None
    plan_day: int = 0
    plan_basis: int = 0
    context: dict[str, Any] | None = None  # the context sent with next-arm (None: none sent)


@dataclass
class CellReplay:
    """The outcome of replaying one cell for players ``str(i)``, i in ``run_ids``."""

    cell: Cell
    run_ids: list[int]
    seed: int
    horizon: int
    experiment_id: int
    logs: list[list[SentDecision]]
    faults: dict[str, int] = field(default_factory=dict)
    checks: dict[str, int] = field(default_factory=dict)
    # A pooling cell: the prior snapshots the service made at each day's end (id -> the
    # snapshot as answered); its players form one cohort.
    priors: dict[int, dict[str, Any]] = field(default_factory=dict)
    enroll_days: int = 1  # the players enrolled over this many calendar days (one cohort)

    @property
    def pooled(self) -> bool:
        return self.cell.config.pooling is not None

    def prior_of(self, snapshot_id: int | None) -> Prior | None:
        """The core's prior of a snapshot the service reported (None: none, or one without a prior)."""
        snap = None if snapshot_id is None else self.priors[snapshot_id]
        if snap is None or snap["params"] is None:
            return None
        return Prior.from_json(json.dumps(snap["params"]))

    def arms_by_day(self) -> IntArray:
        """Arm of study day t (row t - 1) per player (column), -1 where the player had no day t."""
        out = np.full((self.horizon, len(self.run_ids)), -1, dtype=np.int64)
        for j, log in enumerate(self.logs):
            for d in log:
                out[d.day - 1, j] = d.arm
        return out

    def rewards_by_calendar_day(self) -> FloatArray:
        """Reward posted for the player's own calendar day d (row d - 1; its first day is 1) per
        player; NaN where none was posted."""
        out = np.full((self.horizon, len(self.run_ids)), np.nan)
        for j, log in enumerate(self.logs):
            for d in log:
                if d.sent and d.steps is not None:
                    out[d.calendar_day - 1, j] = d.steps
        return out

    @property
    def decisions(self) -> int:
        return sum(len(log) for log in self.logs)


def experiment_body(name: str, config: BanditConfig, seed: int, arm_names: Sequence[str] = ARM_NAMES) -> dict[str, Any]:
    """The POST /experiments body for a core config (the API takes the core's configs as-is), on the
    virtual calendar: simulated players live on made-up dates."""
    if len(arm_names) != config.n_arms:
        raise ValueError("one name per arm")
    pooling = {} if config.pooling is None else {"pooling": config.pooling.model_dump(mode="json")}
    return pooling | {
        "name": name,
        "arms": [{"name": n, "value": v} for n, v in zip(arm_names, config.arm_values, strict=True)],
        "strategy": config.strategy.model_dump(mode="json"),
        "oracle": config.oracle.model_dump(mode="json"),
        "forced_pulls": config.forced_pulls,
        "seed": seed,
        "calendar": "virtual",
        "min_propensity": config.min_propensity,
    }


def _same_decision(a: dict[str, Any], b: dict[str, Any]) -> bool:
    keys = ("decision_id", "day", "date", "propensity", "probabilities", "reason", "config_version", "forced",
            "prior_snapshot_id")
    return all(a.get(k) == b.get(k) for k in keys) and a["arm"]["index"] == b["arm"]["index"]


def _floats(values: Sequence[Any] | None) -> tuple[float, ...] | None:
    return None if values is None else tuple(float(v) for v in values)


class _CellRun:
    """One cell's replay in progress: each player's sent decisions, the late rewards held back,
    the problems found and the fault counts."""

    def __init__(self, client: StrideClient, key: str, ids: list[int], plan: FaultPlan, start: dt.date,
                 starts: IntArray, horizon: int, contexts: DayContexts | None = None,
                 context_names: list[str] | None = None, moderation: FloatArray | None = None) -> None:
        self.client, self.key, self.ids, self.plan, self.start = client, key, ids, plan, start
        self.starts, self.horizon = starts, horizon
        # a contextual cell: the runs' contexts and the features sent; the arms' moderation by context
        self.contexts, self.context_names, self.moderation = contexts, context_names, moderation
        n = len(ids)
        self.logs: list[list[SentDecision]] = [[] for _ in range(n)]
        self.pending: list[SentDecision | None] = [None] * n
        self.problems: list[str] = []
        self.checks = {"retried_next_arm": 0, "duplicate_rewards": 0, "late_rewards": 0, "dropped_rewards": 0,
                       "skipped_days": 0}

    def own_day(self, j: int, d: int) -> int | None:
        """Player ``j``'s day of its own study calendar on calendar day ``d`` (1 on the day it
        starts), None outside its ``horizon`` days."""
        u = d - int(self.starts[j])
        return u if 1 <= u <= self.horizon else None

    async def ask(self, j: int, d: int) -> SentDecision | None:
        """Player ``j``'s next-arm on calendar day ``d`` (unless skipped or not enrolled that day;
        retried if planned)."""
        client, key, plan, problems = self.client, self.key, self.plan, self.problems
        u = self.own_day(j, d)
        if u is None:
            return None
        if plan.skip[u - 1, j]:
            self.checks["skipped_days"] += 1
            return None
        pid = str(self.ids[j])
        date = self.start + dt.timedelta(days=d - 1)
        context = None
        if self.contexts is not None and self.context_names is not None:
            context = features(self.contexts, u, j, self.context_names)
        extra = {} if context is None else {"context": context}
        out = await client.next_arm(pid, date, key=key, **extra)
        if out.get("context") != context:
            problems.append(f"player {pid} {date}: next-arm answered context {out.get('context')}, sent {context}")
        if plan.retry[u - 1, j]:
            again = await client.next_arm(pid, date, key=key, **extra)
            self.checks["retried_next_arm"] += 1
            if not _same_decision(out, again):
                problems.append(f"player {pid} {date}: retried next-arm gave {again} after {out}")
        log = self.logs[j]
        expected_day = len(log) + 1
        if out["day"] != expected_day or out.get("date", date.isoformat()) != date.isoformat():
            problems.append(f"player {pid} {date}: day {out['day']} date {out.get('date')}, expected day {expected_day}")
        sent = SentDecision(
            calendar_day=u, date=date, day=int(out["day"]), decision_id=str(out["decision_id"]),
            arm=int(out["arm"]["index"]), propensity=float(out["propensity"]), forced=bool(out.get("forced", False)),
            config_version=int(out["config_version"]), probabilities=_floats(out.get("probabilities")),
            reason=out.get("reason"), known_before=tuple(x.sent for x in log),
            prior_snapshot_id=out.get("prior_snapshot_id"), context=context,
        )
        log.append(sent)
        return sent

    async def post(self, j: int, dec: SentDecision, duplicate: bool) -> None:
        """Post ``dec``'s reward (twice if ``duplicate``: the second must change nothing)."""
        client, key, problems = self.client, self.key, self.problems
        pid = str(self.ids[j])
        assert dec.steps is not None
        status, body = await client.post_reward(pid, dec.decision_id, dec.steps, key=key)
        dec.sent = True
        if status != 201 or body.get("status") != "stored":
            problems.append(f"player {pid} day {dec.day}: first reward post answered {status} {body}")
        if duplicate:
            self.checks["duplicate_rewards"] += 1
            status, body = await client.post_reward(pid, dec.decision_id, dec.steps, key=key)
            if status != 200 or body.get("status") != "unchanged":
                problems.append(f"player {pid} day {dec.day}: duplicate reward post answered {status} {body}")

    async def reward(self, j: int, d: int, dec: SentDecision | None) -> None:
        """Post a reward held back from an earlier day, then the reward of calendar day ``d``'s
        decision (dropped, held or sent)."""
        plan = self.plan
        late = self.pending[j]
        if late is not None:
            self.pending[j] = None
            self.checks["late_rewards"] += 1
            await self.post(j, late, bool(plan.duplicate[late.calendar_day - 1, j]))
        if dec is None:
            return
        u = dec.calendar_day
        if plan.drop[u - 1, j]:
            self.checks["dropped_rewards"] += 1
        elif plan.late[u - 1, j]:
            self.pending[j] = dec
        else:
            await self.post(j, dec, bool(plan.duplicate[u - 1, j]))

    async def day(self, d: int, simulator: Simulator, base: FloatArray, adjust: FloatArray,
                  shifts: FloatArray | None = None) -> None:
        """Every player's next-arm for day ``d``, the simulator's steps for the arms (with each
        player's arm shifts in a heterogeneous simulator), the rewards."""
        n = len(self.ids)
        decisions = await asyncio.gather(*(self.ask(j, d) for j in range(n)))
        present = [j for j in range(n) if decisions[j] is not None]
        if present:
            cols = np.array(present)
            rows = np.array([decisions[j].calendar_day - 1 for j in present])  # type: ignore[union-attr]
            arms = np.array([decisions[j].arm for j in present], dtype=np.int64)  # type: ignore[union-attr]
            steps = simulator.rewards(base[rows, cols], adjust[rows, cols], arms,
                                      None if shifts is None else shifts[cols],
                                      None if self.moderation is None else self.moderation[rows, cols])
            for j, s in zip(present, steps, strict=True):
                decisions[j].steps = int(s)  # type: ignore[union-attr]
        await asyncio.gather(*(self.reward(j, d, decisions[j]) for j in range(n)))


async def replay_cell(
    client: StrideClient,
    cell: Cell,
    *,
    n_players: int,
    seed: int,
    start: dt.date = DEFAULT_START,
    faults: Faults | None = None,
    run_ids: Sequence[int] | None = None,
    name: str | None = None,
    progress: Callable[[int], object] | None = None,
    check_history: bool = True,
    enroll_days: int = 1,
) -> CellReplay:
    """Replay ``cell`` for ``n_players`` virtual players through the API ``client`` talks to.

    ``enroll_days`` > 1: the players enroll over that many calendar days as the engine's rolling
    enrollment spreads one cohort (``sim.engine.enrollment_starts``), each then playing its own
    ``horizon`` days; a pooling cell's snapshot is asked for at the end of every calendar day.

    ``client`` carries the admin key. Raises ``ReplayCheckError`` on any answer that breaks the
    API's promises (a retried next-arm that differs, a duplicate reward that is not idempotent,
    a wrong study day, a history that differs from what was sent).
    """
    faults = faults or Faults()
    ids = list(range(n_players)) if run_ids is None else [int(i) for i in run_ids]
    n = len(ids)
    simulator = cell.simulator
    horizon = simulator.horizon
    base, adjust = simulator.streams(seed, ids)
    shifts = simulator.shifts(seed, ids)
    plan = faults.plan(seed, n, horizon)
    name = name or f"replay {cell_label(cell)} seed={seed} {secrets.token_hex(4)}"

    body = experiment_body(name, cell.config, seed)
    if cell.field is not None and cell.field.ignore_undelivered:
        body["undelivered"] = "ignore"
    experiment = await client.create_experiment(body)
    exp_id = int(experiment["id"])
    key = await client.create_key(exp_id, label="replay")

    starts = enrollment_starts(n, n, enroll_days)
    contexts = simulator.contexts(seed, ids)
    if cell.field is not None:  # the field mode (sim.replay.field)
        if contexts is not None:
            raise ValueError("the field mode does not replay a simulator with a context model")
        from sim.replay.field import field_run

        run = field_run(client, key, ids, plan, start, cell, seed, faults)
    else:
        run = _CellRun(client, key, ids, plan, start, starts, horizon, contexts, context_names(cell),
                       simulator.moderation(contexts))
    priors: dict[int, dict[str, Any]] = {}
    pooled = cell.config.pooling is not None
    last = int(starts.max()) + horizon
    for d in range(1, last + 1):
        await run.day(d, simulator, base, adjust, shifts)
        if pooled and d < last:  # the day's end: every reward of the day is in
            snap = await client.refresh_priors(exp_id)
            priors[int(snap["id"])] = snap
        if progress is not None:
            progress(n)
    # The last day's late rewards arrive after it.
    await asyncio.gather(*(run.reward(j, last + 1, None) for j in range(n) if run.pending[j] is not None))
    if cell.field is not None:
        await run.finish()  # type: ignore[attr-defined]  # the decisions used offline at the end, recorded

    result = CellReplay(cell, ids, seed, horizon, exp_id, run.logs, plan.counts(), run.checks, priors, enroll_days)
    problems = run.problems
    if check_history:
        problems += await read_back(client, result, key)
        if cell.field is not None:
            problems += await run.read_back(result)  # type: ignore[attr-defined]
    if problems:
        raise ReplayCheckError(cell_label(cell), problems)
    return result


def context_names(cell: Cell) -> list[str] | None:
    """The context features a cell's next-arm sends (None: a cell without context features)."""
    oracle = cell.config.oracle
    if not Policy(cell.config).contextual or not isinstance(oracle, RegressionOracleConfig) or not oracle.context:
        return None
    if cell.simulator.context is None:
        raise ValueError(f"cell {cell.name!r} declares context features but its simulator has no context model")
    return [f.name for f in oracle.context]


async def read_back(client: StrideClient, result: CellReplay, key: str) -> list[str]:
    """Differences between every player's stored history and what the client sent and got."""
    problems: list[str] = []

    async def one(j: int) -> None:
        pid = str(result.run_ids[j])
        sent = result.logs[j]
        if not sent:
            try:
                await client.history(pid, key=key)
            except ApiError as exc:
                if exc.status == 404:
                    return
                raise
            problems.append(f"player {pid}: has a history but no decision was made")
            return
        items = await client.history(pid, key=key)
        if len(items) != len(sent):
            problems.append(f"player {pid}: history has {len(items)} decisions, {len(sent)} were made")
        for got, exp in zip(items, sent, strict=False):
            want = {
                "decision_id": exp.decision_id, "day": exp.day, "date": exp.date.isoformat(), "arm": exp.arm,
                "steps": exp.steps if exp.sent else None, "propensity": exp.propensity,
                "probabilities": exp.probabilities, "reason": exp.reason,
                "config_version": exp.config_version, "forced": exp.forced,
                "prior_snapshot_id": exp.prior_snapshot_id, "context": exp.context,
            }
            have = {k: got.get(k) for k in want}
            have["arm"] = got["arm"]["index"]
            have["probabilities"] = _floats(have["probabilities"])
            if have != want:
                diff = {k: (have[k], want[k]) for k in want if have[k] != want[k]}
                problems.append(f"player {pid} day {exp.day}: stored != sent (stored, sent): {diff}")
        summary = await client.player(pid, key=key)
        n_sent = sum(d.sent for d in sent)
        if summary.get("decisions") != len(sent) or summary.get("rewarded") != n_sent:
            problems.append(
                f"player {pid}: summary says {summary.get('decisions')} decisions / {summary.get('rewarded')} "
                f"rewarded, the client made {len(sent)} / sent {n_sent}"
            )

    await asyncio.gather(*(one(j) for j in range(len(result.run_ids))))
    return problems
