"""Open-loop load of next-arm + reward cycles: a ramp to the ceiling, a sustained phase, overload.

Cycles are sent on a schedule (cycle k at ``t0 + k / rate``), whether or not earlier ones have
been answered; a cycle is next-arm for a player and date, then the reward for that decision.
Latency is measured from the *intended* send time (so client-side queueing under overload counts,
avoiding coordinated omission). Players rotate over ``players`` ids; a player's dates advance one
day per visit and after 70 days a new player takes the slot, so histories stay study-sized.

Phases, per server:

1. ramp: rates ``start_rate * ramp_factor**i`` (up to ``max_rate``), ``step_duration`` s each;
   a step *keeps up* if it completes >= 95% of its cycles within the step plus a grace period,
   with < 1% errors and cycle p99 below ``keep_up_p99_ms``. The ceiling is the completed-cycle
   throughput of the best step that kept up; the ramp stops at the first step that does not.
2. sustained: ``sustain_fraction`` x the ceiling for ``duration`` s, with the server's CPU and
   RSS sampled from /proc every second (memory slope reported).
3. overload: ``overload`` x the ceiling for one step: how many answers are fast 503/429 problem
   details and how many time out.

Every loop is bounded (by its schedule length, a drain timeout and a cap on cycles in flight).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import secrets
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from typing import Any

import httpx
import numpy as np

from sim.replay.client import StrideClient, percentiles
from sim.replay.runner import experiment_body
from sim.replay.server import ProcSample, ServerProcess, process_tree, sample_processes, temporary_postgres

__all__ = ["LoadOptions", "PhaseResult", "run_load", "run_load_suite"]

START = dt.date(2026, 1, 1)
HORIZON = 70


@dataclass(frozen=True)
class LoadOptions:
    duration: float = 30.0
    step_duration: float = 3.0
    start_rate: float = 50.0
    max_rate: float = 2000.0
    ramp_factor: float = 1.5
    sustain_fraction: float = 0.5
    overload: float = 2.0
    players: int = 2000
    connections: int = 64
    timeout: float = 10.0
    keep_up_p99_ms: float = 1000.0
    max_in_flight: int = 20_000
    warmup: float = 2.0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.duration <= 0 or self.step_duration <= 0 or self.start_rate <= 0 or self.max_rate < self.start_rate:
            raise ValueError("durations and rates must be positive, max_rate >= start_rate")
        if self.ramp_factor <= 1.0 or not 0 < self.sustain_fraction <= 1.0:
            raise ValueError("ramp_factor > 1 and 0 < sustain_fraction <= 1")


@dataclass
class PhaseResult:
    name: str
    offered_rate: float
    seconds: float
    scheduled: int = 0
    completed: int = 0
    requests: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    problems: Counter[str] = field(default_factory=Counter)  # "409 date_before_latest": count
    latency_ms: dict[str, dict[str, float | None]] = field(default_factory=dict)
    shed_latency_ms: dict[str, float | None] = field(default_factory=dict)
    achieved_cycles_per_s: float = 0.0
    achieved_requests_per_s: float = 0.0
    errors: int = 0
    server: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["statuses"] = dict(sorted(self.statuses.items()))
        d["problems"] = dict(sorted(self.problems.items()))
        return d


class _Phase:
    """Raw records of one phase: per request (kind, intended start, end, status)."""

    def __init__(self) -> None:
        self.lat: dict[str, list[float]] = {"next_arm": [], "reward": [], "cycle": []}
        self.shed: list[float] = []
        self.statuses: Counter[str] = Counter()
        self.problems: Counter[str] = Counter()
        self.completed = 0
        self.in_flight = 0


class LoadGenerator:
    def __init__(self, url: str, key: str, options: LoadOptions) -> None:
        self.url, self.key, self.o = url, key, options
        limits = httpx.Limits(max_connections=options.connections, max_keepalive_connections=options.connections)
        self.http = httpx.AsyncClient(
            base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=httpx.Timeout(options.timeout),
            transport=httpx.AsyncHTTPTransport(limits=limits), limits=limits,
        )
        self.k = 0  # global cycle counter: players and dates keep advancing across phases
        self.run_tag = secrets.token_hex(3)

    async def aclose(self) -> None:
        await self.http.aclose()

    def _target(self, k: int) -> tuple[str, str]:
        slot, visit = k % self.o.players, k // self.o.players
        generation, day = divmod(visit, HORIZON)
        return f"L{self.run_tag}g{generation}s{slot}", (START + dt.timedelta(days=day)).isoformat()

    async def _call(self, ph: _Phase, kind: str, path: str, body: dict[str, Any], since: float) -> Any:
        sent = time.perf_counter()
        try:
            r = await self.http.post(path, json=body)
        except httpx.PoolTimeout:
            # Never sent: every connection was busy for the whole timeout (a client-side queue).
            ph.statuses["client_queue_timeout"] += 1
            return None
        except httpx.TimeoutException:
            ph.statuses["timeout"] += 1
            return None
        except httpx.HTTPError as exc:
            ph.statuses[type(exc).__name__] += 1
            return None
        now = time.perf_counter()
        ph.statuses[str(r.status_code)] += 1
        if r.status_code >= 400:  # which problem: the stable code of the problem+json body
            try:
                ph.problems[f"{r.status_code} {r.json().get('code')}"] += 1
            except ValueError:
                ph.problems[f"{r.status_code} (no problem body)"] += 1
        if r.status_code in (429, 503):
            ph.shed.append(now - sent)
            return None
        if r.status_code >= 400:
            return None
        ph.lat[kind].append(now - since)
        return r.json()

    async def _cycle(self, ph: _Phase, k: int, intended: float) -> None:
        ph.in_flight += 1
        try:
            player, date = self._target(k)
            dec = await self._call(ph, "next_arm", f"/players/{player}/next-arm", {"date": date}, intended)
            if dec is None:
                return
            start = time.perf_counter()
            steps = 4000 + 1500 * int(dec["arm"]["index"]) + (k * 7919) % 3000
            ok = await self._call(ph, "reward", f"/players/{player}/rewards",
                                  {"decision_id": dec["decision_id"], "steps": steps}, start)
            if ok is not None:
                ph.completed += 1
                ph.lat["cycle"].append(time.perf_counter() - intended)
        finally:
            ph.in_flight -= 1

    async def phase(self, name: str, rate: float, seconds: float, root_pid: int | None,
                    grace: float | None = None) -> PhaseResult:
        """Send ``rate`` cycles/s for ``seconds``; wait up to ``grace`` s for stragglers."""
        ph = _Phase()
        n = max(1, int(rate * seconds))
        tasks: set[asyncio.Task[None]] = set()
        samples: list[ProcSample] = []
        sampler = asyncio.create_task(self._sample(root_pid, samples)) if root_pid else None
        t0 = time.perf_counter() + 0.05
        for i in range(n):
            intended = t0 + i / rate
            delay = intended - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            if ph.in_flight >= self.o.max_in_flight:
                ph.statuses["client_overflow"] += 1  # bounded memory: the cycle is counted as failed
                continue
            task = asyncio.create_task(self._cycle(ph, self.k, intended))
            self.k += 1
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        send_end = time.perf_counter()
        grace = self.o.timeout * 2 + 1 if grace is None else grace
        if tasks:
            _, pending = await asyncio.wait(set(tasks), timeout=grace)
            for t in pending:
                t.cancel()
            if pending:
                ph.statuses["unfinished"] += len(pending)
                await asyncio.gather(*pending, return_exceptions=True)
        end = time.perf_counter()
        if sampler is not None:
            sampler.cancel()
            await asyncio.gather(sampler, return_exceptions=True)
            samples.append(sample_processes(process_tree(root_pid or 0)))
        window = max(send_end - t0, 1e-9)
        res = PhaseResult(name, rate, round(end - t0, 3), scheduled=n, completed=ph.completed)
        res.statuses = ph.statuses
        res.problems = ph.problems
        res.requests = sum(v for k, v in ph.statuses.items() if k.isdigit())
        res.errors = sum(v for k, v in ph.statuses.items() if not k.startswith("2"))
        res.latency_ms = {k: {"n": len(v), **percentiles(v)} for k, v in ph.lat.items()}  # type: ignore[dict-item]
        res.shed_latency_ms = {"n": len(ph.shed), **percentiles(ph.shed)}  # type: ignore[dict-item]
        # Throughput over the sending window (completions that straggle past it count too).
        res.achieved_cycles_per_s = round(ph.completed / max(end - t0, window), 1)
        res.achieved_requests_per_s = round(res.requests / max(end - t0, window), 1)
        if samples:
            res.server = _server_stats(samples)
        return res

    async def _sample(self, root_pid: int, out: list[ProcSample]) -> None:
        while True:  # cancelled at the end of the phase
            # the tree is re-read each time: uvicorn's workers start after the supervisor
            out.append(sample_processes(process_tree(root_pid)))
            await asyncio.sleep(1.0)


def _server_stats(samples: list[ProcSample]) -> dict[str, Any]:
    first, last = samples[0], samples[-1]
    dt_s = max(last.at - first.at, 1e-9)
    rss = np.array([s.rss_bytes for s in samples], dtype=np.float64) / 2**20
    at = np.array([s.at for s in samples])
    slope = float(np.polyfit(at - at[0], rss, 1)[0] * 60.0) if len(samples) >= 3 else None
    return {
        "cpu_percent": round((last.cpu_s - first.cpu_s) / dt_s * 100.0, 1),  # 100 = one core
        "rss_mb_first": round(float(rss[0]), 1),
        "rss_mb_last": round(float(rss[-1]), 1),
        "rss_mb_max": round(float(rss.max()), 1),
        "rss_mb_per_min": None if slope is None else round(slope, 2),
        "processes": last.processes,
        "samples": len(samples),
    }


def _keeps_up(p: PhaseResult, o: LoadOptions) -> bool:
    p99 = p.latency_ms["cycle"].get("p99")
    return (
        p.completed >= 0.95 * p.scheduled
        and p.errors <= 0.01 * max(p.scheduled, 1)
        and p99 is not None and p99 <= o.keep_up_p99_ms
    )


async def run_load(url: str, admin_key: str, options: LoadOptions, root_pid: int | None = None) -> dict[str, Any]:
    """Ramp, sustained and overload phases against the server at ``url``."""
    from app.bandit import BanditConfig, EGreedyConfig, RegressionOracleConfig
    from sim.simulators import ARM_VALUES

    config = BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.03),
                          oracle=RegressionOracleConfig.model_validate({}), forced_pulls=4)
    async with StrideClient(url, key=admin_key, concurrency=4) as admin:
        exp = await admin.create_experiment(experiment_body(f"load {secrets.token_hex(4)}", config, seed=1))
        key = await admin.create_key(int(exp["id"]), label="load")
    o = options
    gen = LoadGenerator(url, key, o)
    log = sys.stderr if o.progress else None
    try:
        await gen.phase("warmup", o.start_rate, o.warmup, None)
        ramp: list[dict[str, Any]] = []
        ceiling = 0.0
        rate = o.start_rate
        for _ in range(64):  # bounded: the rate grows geometrically to max_rate
            p = await gen.phase(f"ramp@{rate:g}", rate, o.step_duration, root_pid, grace=max(2.0, o.step_duration))
            ok = _keeps_up(p, o)
            ramp.append({**p.as_dict(), "keeps_up": ok})
            if log:
                print(f"  ramp {rate:7.1f}/s: {p.achieved_cycles_per_s:7.1f} cycles/s, p99 "
                      f"{p.latency_ms['cycle'].get('p99')} ms, errors {p.errors} -> {'ok' if ok else 'saturated'}",
                      file=log)
            if not ok:
                break
            ceiling = max(ceiling, p.achieved_cycles_per_s)
            if rate >= o.max_rate:
                break
            rate = min(o.max_rate, rate * o.ramp_factor)
        if ceiling <= 0:
            ceiling = o.start_rate / o.ramp_factor
        await asyncio.sleep(1.0)  # let the saturated step's backlog clear
        sustained_rate = round(o.sustain_fraction * ceiling, 1)
        sustained = await gen.phase("sustained", sustained_rate, o.duration, root_pid)
        if log:
            print(f"  sustained {sustained_rate}/s for {o.duration:g} s: p99 {sustained.latency_ms['next_arm'].get('p99')}"
                  f" ms (next-arm), errors {sustained.errors}", file=log)
        overload = None
        if o.overload > 0:
            overload = await gen.phase("overload", round(o.overload * ceiling, 1), o.step_duration, root_pid)
    finally:
        await gen.aclose()
    s = sustained
    req_p99 = [s.latency_ms[k].get("p99") for k in ("next_arm", "reward")]
    summary = {
        "ceiling_cycles_per_s": round(ceiling, 1),
        "ceiling_requests_per_s": round(2 * ceiling, 1),
        "sustained_cycles_per_s": s.achieved_cycles_per_s,
        "sustained_requests_per_s": s.achieved_requests_per_s,
        "sustained_latency_ms": {k: s.latency_ms[k] for k in ("next_arm", "reward", "cycle")},
        "sustained_errors": s.errors,
        "server": s.server,
        "targets": {
            "zero_errors_at_sustained": s.errors == 0,
            "p99_le_25ms_at_sustained": all(p is not None and p <= 25.0 for p in req_p99),
            "memory_flat": (s.server.get("rss_mb_per_min") is not None and abs(s.server["rss_mb_per_min"]) < 1.0)
            if s.server else None,
        },
    }
    if overload is not None:
        st = overload.statuses
        summary["overload"] = {
            "offered_cycles_per_s": overload.offered_rate,
            "shed_503": st.get("503", 0), "shed_429": st.get("429", 0), "server_timeouts": st.get("timeout", 0),
            "client_queue_timeouts": st.get("client_queue_timeout", 0),
            "other_errors": overload.errors - st.get("503", 0) - st.get("429", 0) - st.get("timeout", 0)
            - st.get("client_queue_timeout", 0),
            "shed_latency_ms": overload.shed_latency_ms,
            "answered_2xx": sum(v for k, v in st.items() if k.startswith("2")),
        }
    return {
        "options": asdict(o),
        "summary": summary,
        "ramp": ramp,
        "sustained": s.as_dict(),
        "overload": overload.as_dict() if overload else None,
    }


def _parse_backend(spec: str) -> tuple[str, int]:
    name, _, workers = spec.strip().partition(":")
    if name not in ("sqlite", "postgres"):
        raise ValueError(f"unknown backend {spec!r} (sqlite[:n] or postgres[:n])")
    return name, int(workers or 1)


def run_load_suite(options: LoadOptions, backends: list[str], url: str | None = None,
                   admin_key: str | None = None,
                   postgres_url: str = "postgresql+psycopg://postgres@127.0.0.1:5432/test",
                   server_env: dict[str, str] | None = None) -> dict[str, Any]:
    """``run_load`` against a given server, or against self-started servers per backend."""
    import os

    runs: list[dict[str, Any]] = []
    failures: list[str] = []
    meta = {"cpus": os.cpu_count(), "note": "load generator and server share this machine's CPUs",
            "server_env": server_env or {}}
    if url is not None:
        if not admin_key:
            raise ValueError("--url needs --admin-key")
        runs.append({"backend": url, **asyncio.run(run_load(url, admin_key, options))})
        return {"machine": meta, "runs": runs, "failures": failures}
    admin_pg = postgres_url.rsplit("/", 1)[0] + "/postgres"
    for spec in backends:
        name, workers = _parse_backend(spec)
        label = f"{name}:{workers}"
        if options.progress:
            print(f"load: {label}", file=sys.stderr)
        try:
            with contextlib.ExitStack() as stack:
                db_url = stack.enter_context(temporary_postgres(admin_pg)) if name == "postgres" else None
                server = stack.enter_context(ServerProcess(db_url, workers=workers, env=server_env))
                try:
                    out = asyncio.run(run_load(server.url, server.admin_key, options, server.root_pid))
                except Exception as exc:
                    raise RuntimeError(f"{exc}\nserver log:\n{server.log_tail(2000)}") from exc
            runs.append({"backend": label, "workers": workers, **out})
        except Exception as exc:
            failures.append(f"{label}: {type(exc).__name__}: {exc}")
            runs.append({"backend": label, "workers": workers, "error": f"{type(exc).__name__}: {exc}"})
    return {"machine": meta, "runs": runs, "failures": failures}
