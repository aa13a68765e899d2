"""The replay's field mode: a cell with a ``sim.field.Field`` played through the live API.

The same draws as the engine's field model (per player and day from the seed) drive a backend
that behaves as ``sim.field`` describes:

- on an online day it names the day's available arms in next-arm (``available_arms``, when not
  all are), posts the reward and a delivery report (``delivered`` true or false);
- at the end of an online day followed by an offline spell it asks for a plan for the spell's
  days (``POST /players/{pid}/plan``, with the next day's available arms) and caches it;
- on an offline day it uses the plan's decision for the date and holds the reward;
- on its next online day (or after the last day) it first records every decision it used
  (next-arm ``{"date", "plan_id"}``, which must answer the plan's entry with reason ``plan``),
  posts their rewards and delivery reports, and only then asks next-arm for the day.

``field_core_check`` recomputes every decision with the core from its own basis: a live one from
the rewards the service had folded when it was asked (a reward of a decision reported
undelivered is not folded under ``undelivered: ignore``) among its available arms; a planned one
from its plan's basis, on the plan's study day with the plan's draws. ``field_read_back`` checks
that every delivery report and plan reference was stored.
"""

from __future__ import annotations

import asyncio
import datetime as dt
from typing import Any

import numpy as np

from app.bandit import REASONS, Policy, player_key, player_keys
from app.bandit.policy import reason_name
from sim.engine import Cell
from sim.field import FieldDraws
from sim.replay.client import StrideClient
from sim.replay.faults import FaultPlan, Faults
from sim.replay.runner import CellReplay, SentDecision, _CellRun, _floats, _same_decision
from sim.simulators import ARM_NAMES

__all__ = ["FieldRun", "engine_reasons", "field_core_check", "field_read_back", "field_run"]


class FieldRun(_CellRun):
    """``_CellRun`` for a cell with a field (the client fault plan is not combined with it)."""

    def __init__(self, client: StrideClient, key: str, ids: list[int], plan: FaultPlan, start: dt.date,
                 draws: FieldDraws, ignore_undelivered: bool, spell_days: int) -> None:
        super().__init__(client, key, ids, plan, start, np.zeros(len(ids), dtype=np.int64), draws.offline.shape[0])
        self.draws, self.ignore, self.spell_days = draws, ignore_undelivered, spell_days
        n = len(ids)
        self.plans: list[dict[str, Any] | None] = [None] * n
        self.plan_known: list[tuple[bool, ...]] = [() for _ in range(n)]
        self.unrecorded: list[list[SentDecision]] = [[] for _ in range(n)]
        self.checks.update(plans=0, planned_decisions=0, restricted_decisions=0, delivery_reports=0, undelivered=0)

    def _known(self, j: int) -> tuple[bool, ...]:
        """Which of the player's decisions so far the service folds: rewarded, and not reported
        undelivered under ``ignore``."""
        return tuple(x.sent and not (self.ignore and x.delivered is False) for x in self.logs[j])

    def _names(self, mask: np.ndarray) -> list[str] | None:
        return None if mask.all() else [ARM_NAMES[a] for a in np.flatnonzero(mask)]

    async def ask(self, j: int, d: int) -> SentDecision | None:
        pid, date = str(self.ids[j]), self.start + dt.timedelta(days=d - 1)
        if self.draws.offline[d - 1, j]:
            return self._from_plan(j, d, date)
        await self.flush(j)
        mask = self.draws.available[d - 1, j]
        names = self._names(mask)
        out = await self.client.next_arm(pid, date, key=self.key, **({} if names is None else {"available_arms": names}))
        log = self.logs[j]
        if out["day"] != len(log) + 1 or out.get("available_arms") != names:
            self.problems.append(f"player {pid} {date}: day {out['day']} available {out.get('available_arms')}, "
                                 f"expected day {len(log) + 1} available {names}")
        self.checks["restricted_decisions"] += names is not None
        sent = SentDecision(
            calendar_day=d, date=date, day=int(out["day"]), decision_id=str(out["decision_id"]),
            arm=int(out["arm"]["index"]), propensity=float(out["propensity"]), forced=bool(out["forced"]),
            config_version=int(out["config_version"]), probabilities=_floats(out.get("probabilities")),
            reason=out.get("reason"), known_before=self._known(j), available=tuple(bool(x) for x in mask),
        )
        log.append(sent)
        return sent

    def _from_plan(self, j: int, d: int, date: dt.date) -> SentDecision:
        plan = self.plans[j]
        assert plan is not None, "an offline day without a plan"
        i = (date - dt.date.fromisoformat(plan["start_date"])).days
        entry = plan["items"][i]
        sent = SentDecision(
            calendar_day=d, date=date, day=len(self.logs[j]) + 1, decision_id="", arm=int(entry["arm"]["index"]),
            propensity=float(entry["propensity"]), forced=bool(entry["forced"]), config_version=int(plan["config_version"]),
            probabilities=_floats(entry["probabilities"]), reason="plan", known_before=self.plan_known[j],
            available=None if plan["available_arms"] is None else tuple(n in plan["available_arms"] for n in ARM_NAMES[
                :len(entry["probabilities"])]),
            plan_id=str(plan["plan_id"]), plan_day=int(entry["day"]), plan_basis=int(plan["basis_decisions"]),
        )
        self.logs[j].append(sent)
        self.unrecorded[j].append(sent)
        self.checks["planned_decisions"] += 1
        return sent

    async def flush(self, j: int) -> None:
        """Record the decisions used offline, then post their rewards and delivery reports."""
        pid = str(self.ids[j])
        for dec in self.unrecorded[j]:
            out = await self.client.next_arm(pid, dec.date, key=self.key, plan_id=dec.plan_id)
            dec.decision_id = str(out["decision_id"])
            again = await self.client.next_arm(pid, dec.date, key=self.key, plan_id=dec.plan_id)
            if (out["arm"]["index"], _floats(out["probabilities"]), out["reason"], out["plan_id"], out["day"]) != (
                    dec.arm, dec.probabilities, "plan", dec.plan_id, dec.day) or not _same_decision(out, again):
                self.problems.append(f"player {pid} {dec.date}: recording the plan's decision answered {out} "
                                     f"(then {again}), expected arm {dec.arm} {dec.probabilities} day {dec.day}")
            await self._report(j, dec)
        self.unrecorded[j] = []

    async def _report(self, j: int, dec: SentDecision) -> None:
        await self.post(j, dec, False)
        delivered = bool(self.draws.delivered[dec.calendar_day - 1, j])
        status, body = await self.client.post_delivery(str(self.ids[j]), dec.decision_id, delivered, key=self.key)
        if status != 201 or body.get("delivered") is not delivered:
            self.problems.append(f"player {self.ids[j]} day {dec.day}: delivery report answered {status} {body}")
        dec.delivered = delivered
        self.checks["delivery_reports"] += 1
        self.checks["undelivered"] += not delivered

    async def reward(self, j: int, d: int, dec: SentDecision | None) -> None:
        if dec is None or dec.plan_id is not None:  # a planned day's reward waits for the backend's return
            return
        await self._report(j, dec)
        if d < self.horizon and self.draws.offline[d, j]:  # a spell starts tomorrow: fetch its plan now
            mask = self.draws.available[d, j]
            days = min(self.spell_days, self.horizon - d)
            self.plans[j] = await self.client.plan(str(self.ids[j]), self.start + dt.timedelta(days=d), days,
                                                   key=self.key, available_arms=self._names(mask))
            self.plan_known[j] = self._known(j)
            self.checks["plans"] += 1

    async def finish(self) -> None:
        await asyncio.gather(*(self.flush(j) for j in range(len(self.ids))))

    async def read_back(self, result: CellReplay) -> list[str]:
        return await field_read_back(self.client, result, self.key)


def field_run(client: StrideClient, key: str, ids: list[int], plan: FaultPlan, start: dt.date, cell: Cell,
              seed: int, faults: Faults) -> FieldRun:
    """The replay of a cell with a field (not combined with the client fault plan)."""
    assert cell.field is not None
    if faults.any:
        raise ValueError("the field mode does not combine with the client fault plan")
    if cell.config.pooling is not None:
        raise ValueError("the field mode does not run pooled cells (nor does the engine's field model)")
    draws = cell.field.draws(player_keys(seed, [str(i) for i in ids]), cell.simulator.horizon, cell.config.n_arms)
    return FieldRun(client, key, ids, plan, start, draws, cell.field.ignore_undelivered, cell.field.spell_days)


def field_core_check(result: CellReplay) -> tuple[int, list[str]]:
    """``core_check`` for a field replay (see the module)."""
    policy = Policy(result.cell.config)
    mismatches: list[str] = []
    total = 0
    for j, log in enumerate(result.logs):
        pid = str(result.run_ids[j])
        key = player_key(result.seed, pid)
        arms_all = [d.arm for d in log]
        steps_all = [0.0 if d.steps is None else float(d.steps) for d in log]
        for t, dec in enumerate(log):
            basis = dec.plan_basis if dec.plan_id is not None else t
            known = list(dec.known_before[:basis])
            state = policy.fold_one(arms_all[:basis], [s if k else 0.0 for s, k in zip(steps_all, known, strict=False)],
                                    known)
            day = dec.plan_day if dec.plan_id is not None else t + 1
            mask = None if dec.available is None or all(dec.available) else list(dec.available)
            want = policy.decide_one(state, day, *policy.draws_one(key, day, plan=dec.plan_id is not None),
                                     available=mask)
            reason = "plan" if dec.plan_id is not None else want.reason
            total += 1
            if (want.arm, want.probabilities, reason) != (dec.arm, dec.probabilities, dec.reason):
                mismatches.append(f"player {pid} day {t + 1}: service arm {dec.arm} {dec.probabilities} "
                                  f"{dec.reason}, core arm {want.arm} {want.probabilities} {reason}")
    return total, mismatches


async def field_read_back(client: StrideClient, result: CellReplay, key: str) -> list[str]:
    """Every delivery report and plan reference the backend sent, read back from the histories."""
    problems: list[str] = []

    async def one(j: int) -> None:
        pid = str(result.run_ids[j])
        items = await client.history(pid, key=key)
        for got, exp in zip(items, result.logs[j], strict=False):
            if (got.get("delivered"), got.get("plan_id")) != (exp.delivered, exp.plan_id):
                problems.append(f"player {pid} day {exp.day}: stored delivered={got.get('delivered')} "
                                f"plan_id={got.get('plan_id')}, sent {exp.delivered} {exp.plan_id}")

    await asyncio.gather(*(one(j) for j in range(len(result.run_ids))))
    return problems


def engine_reasons(result: CellReplay, reason: np.ndarray, planned: np.ndarray | None,
                   available: np.ndarray | None) -> np.ndarray:
    """The reasons the service logs for the engine's decisions: ``plan`` for a planned one, the
    restricted name (``...:avail``) where not every arm was available, else ``REASONS``."""
    names = np.array(REASONS, dtype=object)[reason]
    if available is None:
        return names
    out = names.copy()
    for j, t in zip(*np.nonzero(~available.all(axis=2)), strict=True):
        out[j, t] = reason_name(int(reason[j, t]), True)
    if planned is not None:
        out[planned] = "plan"
    return out
