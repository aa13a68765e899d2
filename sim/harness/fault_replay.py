"""A fault-tolerant replay through the live API, with faults injected at chosen request counts.

Workers drive players day by day (next-arm for the day's date, then the day's reward), retrying a
request on connection errors and 503 answers until it is acknowledged (2xx). Every acknowledged
decision (player, date -> decision id, day, arm) and reward (decision id -> steps) is recorded.
Some calls are repeated on purpose (an earlier date's next-arm, the same reward again): their
answers must equal what was acknowledged before. A fault task fires at random request counts
(kill -9 + restart of the server, or a stop/start of PostgreSQL); afterwards ``verify`` reads
every history back and counts lost, changed and duplicate writes.

With ``plan_share`` > 0 players also go offline (spells of ``spell_days`` days on about that share
of the days, seeded): at the end of the online day before a spell the player's backend asks for a
plan (POST /players/{pid}/plan), skips the spell's days, and when back records each of them with
next-arm ``{"date", "plan_id"}`` before the day's own call; those acknowledged decisions and their
rewards are verified like the others, and their stored ``plan_id`` too. With ``faults_during_plans``
a fault fires only while a plan is being requested or recorded.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import random
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import httpx

from sim.harness.api import START_DATE, bearer, history, is_problem, steps_for

__all__ = ["Replay", "ReplayStats"]

RETRYABLE_STATUS = (503,)


@dataclass
class ReplayStats:
    attempts: int = 0  # HTTP requests sent (every retry counts)
    statuses: Counter[int] = field(default_factory=Counter)
    transport_errors: Counter[str] = field(default_factory=Counter)
    acked_decisions: int = 0
    acked_rewards: int = 0
    repeats_checked: int = 0
    violations: list[str] = field(default_factory=list)
    faults: int = 0
    fault_log: list[dict[str, Any]] = field(default_factory=list)
    # Answers given while a fault was active (outage window): (status, seconds, is_problem).
    during_fault: list[tuple[int, float, bool]] = field(default_factory=list)
    max_latency_s: float = 0.0
    elapsed_s: float = 0.0

    def violation(self, msg: str) -> None:
        if len(self.violations) < 200:
            self.violations.append(msg)

    @property
    def server_errors(self) -> int:
        """5xx answers other than 503 (503 is the documented, retryable refusal)."""
        return sum(n for s, n in self.statuses.items() if s >= 500 and s != 503)


FaultFn = Callable[["Replay", int], Awaitable[dict[str, Any]]]


class Replay:
    def __init__(
        self,
        base_url: str,
        key: str,
        *,
        players: int,
        days: int,
        seed: int = 0,
        workers: int = 8,
        prefix: str = "p",
        repeat_rate: float = 0.05,
        timeout: float = 15.0,
        give_up_s: float = 120.0,
        plan_share: float = 0.0,
        spell_days: int = 3,
        faults_during_plans: bool = False,
    ) -> None:
        self.base_url, self.key = base_url, key
        self.players = [f"{prefix}{i:05d}" for i in range(players)]
        self.days, self.seed, self.n_workers = days, seed, workers
        self.repeat_rate, self.timeout, self.give_up_s = repeat_rate, timeout, give_up_s
        self.rng = random.Random(seed)
        self.stats = ReplayStats()
        # (player, date) -> (decision_id, day, arm index, propensity)
        self.decisions: dict[tuple[str, dt.date], tuple[str, int, int, float]] = {}
        self.rewards: dict[str, int] = {}
        self.fault_active = False
        self.done = False
        self.spell_days, self.faults_during_plans = spell_days, faults_during_plans
        self.offline = {p: self._spells(p, plan_share) for p in self.players}
        self.planned: dict[str, str] = {}  # decision id -> the plan it was recorded from (acknowledged)
        self.plan_calls_in_flight = 0
        self.faults_in_plan_calls = 0

    def _spells(self, player: str, share: float) -> set[int]:
        """The player's offline days: spells of ``spell_days`` after an online day (never day 1)."""
        if not share:
            return set()
        rng = random.Random(f"{self.seed}:{player}:offline")
        start = share / (self.spell_days * (1.0 - share))
        days: set[int] = set()
        day = 2
        while day <= self.days:
            if day - 1 not in days and rng.random() < start:
                days.update(range(day, min(day + self.spell_days, self.days + 1)))
                day += self.spell_days
            else:
                day += 1
        return days

    async def _plan_call(self, client: httpx.AsyncClient, method: str, path: str, body: Any) -> httpx.Response:
        self.plan_calls_in_flight += 1
        try:
            return await self._call(client, method, path, body)
        finally:
            self.plan_calls_in_flight -= 1

    @property
    def planned_requests(self) -> int:
        return int(len(self.players) * self.days * (2 + 2 * self.repeat_rate))

    # --- one acknowledged call ----------------------------------------------------------------

    async def _call(self, client: httpx.AsyncClient, method: str, path: str, body: Any) -> httpx.Response:
        deadline = time.monotonic() + self.give_up_s
        delay = 0.01
        while True:
            t0 = time.perf_counter()
            self.stats.attempts += 1
            try:
                r = await client.request(method, path, json=body, headers=bearer(self.key))
            except httpx.TimeoutException as exc:
                self.stats.transport_errors[type(exc).__name__] += 1
                self.stats.violation(f"{method} {path}: no answer in {self.timeout}s ({type(exc).__name__})")
                r = None
            except httpx.TransportError as exc:
                self.stats.transport_errors[type(exc).__name__] += 1
                r = None
            seconds = time.perf_counter() - t0
            if r is not None:
                self.stats.statuses[r.status_code] += 1
                self.stats.max_latency_s = max(self.stats.max_latency_s, seconds)
                if self.fault_active:
                    self.stats.during_fault.append((r.status_code, seconds, is_problem(r)))
                if r.status_code >= 500 and r.status_code != 503:
                    self.stats.violation(f"{method} {path} -> {r.status_code}: {r.text[:200]}")
                if r.status_code >= 400 and not is_problem(r):
                    self.stats.violation(f"{method} {path} -> {r.status_code} is not problem+json: {r.text[:200]}")
                if r.status_code not in RETRYABLE_STATUS and r.status_code < 500:
                    return r
            if time.monotonic() > deadline:
                raise RuntimeError(f"{method} {path}: not acknowledged within {self.give_up_s}s")
            await asyncio.sleep(delay * (0.5 + self.rng.random()))
            delay = min(0.2, delay * 2)

    # --- the players --------------------------------------------------------------------------

    async def _day(self, client: httpx.AsyncClient, player: str, day: int, plan_id: str | None = None) -> None:
        date = START_DATE + dt.timedelta(days=day - 1)
        if plan_id is None:
            r = await self._call(client, "POST", f"/players/{player}/next-arm", {"date": date.isoformat()})
        else:  # recording the plan's decision for a day the backend was offline
            r = await self._plan_call(client, "POST", f"/players/{player}/next-arm",
                                      {"date": date.isoformat(), "plan_id": plan_id})
        if r.status_code not in (200, 201):
            self.stats.violation(f"next-arm {player} {date} -> {r.status_code}: {r.text[:200]}")
            return
        d = r.json()
        if plan_id is not None:
            if d.get("plan_id") != plan_id or d.get("reason") != "plan":
                self.stats.violation(f"{player} {date}: recording plan {plan_id} answered {d}")
            self.planned[d["decision_id"]] = plan_id
        rec = (d["decision_id"], int(d["day"]), int(d["arm"]["index"]), float(d["propensity"]))
        self._check_decision(player, date, rec)
        steps = steps_for(self.seed, player, day)
        r = await self._call(client, "POST", f"/players/{player}/rewards",
                             {"decision_id": rec[0], "steps": steps})
        if r.status_code not in (200, 201):
            self.stats.violation(f"reward {player} day {day} -> {r.status_code}: {r.text[:200]}")
            return
        self.rewards[rec[0]] = steps
        self.stats.acked_rewards += 1
        # Repeat an earlier day's next-arm, or this reward: must answer what was acknowledged.
        if day > 1 and self.rng.random() < self.repeat_rate:
            back = self.rng.randint(1, day)
            bdate = START_DATE + dt.timedelta(days=back - 1)
            r = await self._call(client, "POST", f"/players/{player}/next-arm", {"date": bdate.isoformat()})
            if r.status_code != 200 and r.status_code != 201:
                self.stats.violation(f"repeat next-arm {player} {bdate} -> {r.status_code}")
            else:
                d = r.json()
                self._check_decision(player, bdate, (d["decision_id"], int(d["day"]), int(d["arm"]["index"]),
                                                     float(d["propensity"])))
                self.stats.repeats_checked += 1
        if self.rng.random() < self.repeat_rate:
            r = await self._call(client, "POST", f"/players/{player}/rewards",
                                 {"decision_id": rec[0], "steps": steps})
            if r.status_code != 200:
                self.stats.violation(f"repeated identical reward {rec[0]} -> {r.status_code} (want 200)")
            self.stats.repeats_checked += 1

    def _check_decision(self, player: str, date: dt.date, rec: tuple[str, int, int, float]) -> None:
        known = self.decisions.get((player, date))
        if known is None:
            self.decisions[(player, date)] = rec
            self.stats.acked_decisions += 1
        elif known[:3] != rec[:3]:
            self.stats.violation(f"{player} {date}: acknowledged {known}, a later call answered {rec}")

    async def _worker(self, players: list[str]) -> None:
        limits = httpx.Limits(max_connections=2, max_keepalive_connections=2)
        async with httpx.AsyncClient(base_url=self.base_url, timeout=self.timeout, limits=limits) as client:
            plans: dict[str, tuple[str, list[int]]] = {}  # player -> (plan id, offline days used)
            for day in range(1, self.days + 1):
                for player in players:
                    offline = self.offline[player]
                    if day in offline:  # the backend cannot reach Stride: the plan's decision is used
                        plans[player][1].append(day)
                        continue
                    await self._record(client, player, plans.pop(player, None))
                    await self._day(client, player, day)
                    if day + 1 in offline:
                        plans[player] = (await self._fetch_plan(client, player, day + 1), [])
            for player, plan in plans.items():  # spells that ran to the end
                await self._record(client, player, plan)

    async def _fetch_plan(self, client: httpx.AsyncClient, player: str, first: int) -> str:
        date = START_DATE + dt.timedelta(days=first - 1)
        days = min(self.spell_days, self.days - first + 1)
        r = await self._plan_call(client, "POST", f"/players/{player}/plan", {"start_date": date.isoformat(),
                                                                                "days": days})
        if r.status_code != 201:
            raise RuntimeError(f"plan {player} {date} -> {r.status_code}: {r.text[:200]}")
        return str(r.json()["plan_id"])

    async def _record(self, client: httpx.AsyncClient, player: str, plan: tuple[str, list[int]] | None) -> None:
        if plan is not None:
            for day in plan[1]:
                await self._day(client, player, day, plan[0])

    async def _faults(self, at: list[int], fault: FaultFn) -> None:
        pending = sorted(at)
        while pending and not self.done:
            if self.stats.attempts >= pending[0] and (not self.faults_during_plans or self.plan_calls_in_flight):
                pending.pop(0)
                self.stats.faults += 1
                self.faults_in_plan_calls += self.plan_calls_in_flight > 0
                info = await fault(self, self.stats.attempts)
                self.stats.fault_log.append(info)
            await asyncio.sleep(0.002)

    async def run(self, fault_at: list[int] | None = None, fault: FaultFn | None = None) -> ReplayStats:
        t0 = time.perf_counter()
        groups = [self.players[i :: self.n_workers] for i in range(self.n_workers)]
        tasks = [asyncio.create_task(self._worker(g)) for g in groups if g]
        fault_task = asyncio.create_task(self._faults(fault_at or [], fault)) if fault else None
        try:
            await asyncio.gather(*tasks)
        finally:
            self.done = True
            if fault_task is not None:
                await fault_task
        self.stats.elapsed_s = time.perf_counter() - t0
        return self.stats

    def random_fault_points(self, n: int, lo: float = 0.05, hi: float = 0.95) -> list[int]:
        total = self.planned_requests
        rng = random.Random(self.seed + 7)
        return sorted(rng.randint(int(total * lo), int(total * hi)) for _ in range(n))

    # --- read everything back -----------------------------------------------------------------

    def verify(self, base_url: str | None = None) -> dict[str, int]:
        """Counts of lost/changed/duplicate decisions and lost/changed rewards (all must be 0)."""
        lost = changed = dup = lost_rewards = changed_rewards = extra = gaps = lost_plan_refs = 0
        with httpx.Client(base_url=base_url or self.base_url, timeout=30) as client:
            for player in self.players:
                items = history(client, player, self.key, page_size=100)
                by_date: dict[str, dict[str, Any]] = {}
                ids = set()
                for it in items:
                    if it["date"] in by_date or it["decision_id"] in ids:
                        dup += 1
                    by_date[it["date"]] = it
                    ids.add(it["decision_id"])
                if [it["day"] for it in items] != list(range(1, len(items) + 1)):
                    gaps += 1
                acked = {d: rec for (p, d), rec in self.decisions.items() if p == player}
                extra += len(set(by_date) - {d.isoformat() for d in acked})
                for date, (dec_id, day, arm, _prop) in acked.items():
                    it = by_date.get(date.isoformat())
                    if it is None:
                        lost += 1
                        self.stats.violation(f"lost acknowledged decision {player} {date} {dec_id}")
                        continue
                    if it["decision_id"] != dec_id or it["arm"]["index"] != arm or it["day"] != day:
                        changed += 1
                        self.stats.violation(f"changed decision {player} {date}: acked {dec_id}/{arm}, "
                                             f"stored {it['decision_id']}/{it['arm']['index']}")
                    if dec_id in self.planned and it.get("plan_id") != self.planned[dec_id]:
                        lost_plan_refs += 1
                        self.stats.violation(f"decision {dec_id}: stored plan_id {it.get('plan_id')}, "
                                             f"recorded from {self.planned[dec_id]}")
                    if dec_id in self.rewards:
                        if it["steps"] is None:
                            lost_rewards += 1
                            self.stats.violation(f"lost acknowledged reward {dec_id}")
                        elif it["steps"] != self.rewards[dec_id]:
                            changed_rewards += 1
        return {
            "lost_decisions": lost,
            "changed_decisions": changed,
            "duplicate_decisions": dup,
            "unacknowledged_extra_decisions": extra,
            "day_sequence_gaps": gaps,
            "lost_rewards": lost_rewards,
            "changed_rewards": changed_rewards,
            "lost_plan_references": lost_plan_refs,
            "planned_decisions": len(self.planned),
        }

    def sequence(self) -> list[tuple[str, str, int, int, float]]:
        """(player, date, day, arm, propensity) of every acknowledged decision, sorted."""
        return sorted((p, d.isoformat(), rec[1], rec[2], rec[3]) for (p, d), rec in self.decisions.items())
