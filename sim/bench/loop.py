"""The benchmark's closed loop: ``connections`` keep-alive connections, each sending its next
request as soon as the previous one is answered, for a warm-up and then a measured window."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from sim.harness.http import Connection

__all__ = ["CycleLoad", "Stats", "baseline_work", "closed_loop", "setup_experiment", "summary"]

Work = Callable[[int, Connection, "Stats", Callable[[], bool]], Awaitable[None]]


@dataclass
class Stats:
    latencies: list[float] = field(default_factory=list)
    errors: dict[int, int] = field(default_factory=dict)
    cycles: int = 0

    def add(self, status: int, seconds: float) -> None:
        self.latencies.append(seconds)
        if status >= 400:
            self.errors[status] = self.errors.get(status, 0) + 1


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def summary(stats: Stats, seconds: float) -> dict[str, Any]:
    n = len(stats.latencies)
    return {
        "requests": n,
        "rps": n / seconds,
        "cycles_per_s": stats.cycles / seconds,
        "p50_ms": pct(stats.latencies, 0.50) * 1000,
        "p90_ms": pct(stats.latencies, 0.90) * 1000,
        "p99_ms": pct(stats.latencies, 0.99) * 1000,
        "max_ms": max(stats.latencies, default=float("nan")) * 1000,
        "errors": stats.errors,
    }


async def closed_loop(port: int, auth: str | None, connections: int, seconds: float, warmup: float,
                      work: Work) -> dict[str, Any]:
    conns = [await Connection.open(port, auth) for _ in range(connections)]
    try:
        # warm-up: same work, results discarded
        end = time.perf_counter() + warmup
        scratch = Stats()
        await asyncio.gather(
            *(work(i, c, scratch, lambda: time.perf_counter() > end) for i, c in enumerate(conns))
        )
        stats = Stats()
        start = time.perf_counter()
        end = start + seconds
        await asyncio.gather(
            *(work(i, c, stats, lambda: time.perf_counter() > end) for i, c in enumerate(conns))
        )
        return summary(stats, time.perf_counter() - start)
    finally:
        for c in conns:
            c.close()


async def baseline_work(_: int, conn: Connection, stats: Stats, done: Callable[[], bool]) -> None:
    while not done():
        t0 = time.perf_counter()
        status, _body = await conn.request("GET", "/item")
        stats.add(status, time.perf_counter() - t0)


class CycleLoad:
    """Connection i serves players i, i + C, i + 2C, ...; every player gets day d before day d + 1."""

    # With ``field``: next-arm names the available arms (two of the three, rotating by player and
    # day, every third day all three), on an experiment with undelivered=ignore (see setup_experiment).
    _AVAILABLE = ('"A","B"', '"B","C"', '"A","C"')

    def __init__(self, players: int, connections: int, field: bool = False) -> None:
        self.players = [[f"bench-{p}" for p in range(i, players, connections)] for i in range(connections)]
        self.next = [(1, 0) for _ in range(connections)]  # (day, index into the connection's players)
        self.start = dt.date(2025, 1, 1)
        self.field = field

    def max_day(self) -> int:
        return max(d for d, _ in self.next)

    async def work(self, i: int, conn: Connection, stats: Stats, done: Callable[[], bool]) -> None:
        players = self.players[i]
        day, k = self.next[i]
        while not done():
            pid = players[k]
            date = (self.start + dt.timedelta(days=day - 1)).isoformat()
            if self.field and day % 3:
                names = self._AVAILABLE[(k + day) % 3]
                request = f'{{"date":"{date}","available_arms":[{names}]}}'.encode()
            else:
                request = f'{{"date":"{date}"}}'.encode()
            t0 = time.perf_counter()
            status, body = await conn.request("POST", f"/players/{pid}/next-arm", request)
            t1 = time.perf_counter()
            stats.add(status, t1 - t0)
            if status in (200, 201):
                decision = json.loads(body)
                steps = 4000 + 1500 * decision["arm"]["index"] + (hash((pid, day)) % 1000)
                reward = json.dumps({"decision_id": decision["decision_id"], "steps": steps}).encode()
                status, _ = await conn.request("POST", f"/players/{pid}/rewards", reward)
                stats.add(status, time.perf_counter() - t1)
                stats.cycles += 1
            k += 1
            if k == len(players):
                day, k = day + 1, 0
        self.next[i] = (day, k)


async def setup_experiment(port: int, admin_key: str, name: str = "bench", undelivered: str = "learn") -> str:
    """The benchmark's experiment (the paper's arms, epsilon-greedy + regression) and a client key."""
    conn = await Connection.open(port, admin_key)
    try:
        body = {
            "name": name,
            "undelivered": undelivered,
            "arms": [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}],
            "strategy": {"kind": "egreedy", "epsilon": 0.11},
            "oracle": {"kind": "regression", "lags": 7},
            "forced_pulls": 1,
            "seed": 0,
            "calendar": "virtual",  # its players walk through made-up dates
        }
        status, raw = await conn.request("POST", "/experiments", json.dumps(body).encode())
        assert status == 201, raw
        exp_id = json.loads(raw)["id"]
        status, raw = await conn.request("POST", f"/experiments/{exp_id}/keys", b"{}")
        assert status == 201, raw
        return str(json.loads(raw)["key"])
    finally:
        conn.close()
