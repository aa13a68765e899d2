"""Open-loop load of next-arm + reward cycles: a ramp to the ceiling, a sustained phase, overload.

Cycles are sent on a schedule (cycle i at ``t0 + i / rate``), whether or not earlier ones have
been answered; a cycle is next-arm for a player and date, then the reward for that decision.
Latency is measured from the *intended* send time (so client-side queueing under overload counts,
avoiding coordinated omission).

Players (``Schedule``): a cycle takes the player that has waited longest among those with no
cycle in flight, and the player's date advances one day per visit; after 70 days a fresh player
id takes the slot, so histories stay study-sized. A player therefore never has two cycles in
flight, and its dates are sent in calendar order. (The earlier rotation ``slot = i % players``
sent day d + 1 on schedule even while day d was still in flight; whenever latency exceeded
``players / rate``, or two requests were reordered on their way, the later date was decided
first and the earlier one was refused with 409 ``date_before_latest``: the service's documented
answer, not a defect. See tests/replay/test_load_schedule.py.) A player whose cycle ended with
no answer (time-out, broken connection, cut off at the end of a phase) is retired: the server may
still act on the lost request, so a fresh id takes its slot. If every player is busy, a new slot
is added (bounded by ``max_in_flight``).

The HTTP client is ``app.bench.Connection``: a minimal asyncio HTTP/1.1 keep-alive client that
costs far less CPU per request than httpx, in a pool of ``connections`` connections (one request
at a time each). The generator runs in ``generators`` spawned processes (0: in this process);
each sends its share of the same schedule (cycle i goes to process ``i % generators``, with its
own players), and this process orchestrates and samples CPU and memory from /proc every second:
the server's process tree, the generator processes, PostgreSQL's processes, and the machine.

Phases, per server:

1. ramp: rates ``start_rate * ramp_factor**i`` (up to ``max_rate``), ``step_duration`` s each;
   a step *keeps up* if it completes >= 95% of its cycles within the step plus a grace period,
   with <= 1% errors and cycle p99 below ``keep_up_p99_ms``. At the first step that does not,
   ``refine`` more steps bisect (geometrically) between the last rate that kept up and it. The
   ceiling is the completed-cycle throughput of the best step that kept up.
2. sustained: ``sustain_fraction`` x the ceiling for ``duration`` s (memory slope reported).
3. overload: one step at each multiple of the ceiling in ``overload``: how many answers are
   503/429 problem details, how fast, and how many requests time out.

Every loop is bounded (by its schedule length, a drain timeout and a cap on cycles in flight).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import math
import multiprocessing
import os
import secrets
import sys
import threading
import time
import traceback
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import Connection as Pipe
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from app.bench import Connection
from sim.replay.client import StrideClient, percentiles
from sim.replay.runner import experiment_body
from sim.replay.server import ProcSample, ServerProcess, process_tree, sample_processes, temporary_postgres

__all__ = ["LoadOptions", "LoadWorker", "PhaseResult", "Schedule", "Visit", "run_load", "run_load_suite"]

START = dt.date(2026, 1, 1)
HORIZON = 70
_SHED = (429, 503)


@dataclass(frozen=True)
class LoadOptions:
    duration: float = 30.0
    step_duration: float = 3.0
    start_rate: float = 50.0
    max_rate: float = 5000.0
    ramp_factor: float = 1.5
    refine: int = 2
    sustain_fraction: float = 0.5
    overload: tuple[float, ...] = (2.0, 4.0)
    players: int = 2000
    connections: int = 1024
    generators: int = 1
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
        if self.generators < 0 or self.connections < max(1, self.generators) or self.players < max(1, self.generators):
            raise ValueError("generators >= 0, and at least one connection and one player per generator")
        if isinstance(self.overload, int | float):  # a single multiple
            object.__setattr__(self, "overload", (float(self.overload),) if self.overload > 0 else ())
        object.__setattr__(self, "overload", tuple(float(m) for m in self.overload if m > 0))


# --- players and dates ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Visit:
    slot: int
    generation: int
    day: int  # 0-based day of the player's study
    player: str
    date: str


class Schedule:
    """Which player and date each cycle visits: never two cycles of one player in flight.

    ``take()`` gives the free slot that has waited longest (a new slot if none is free) at its
    next date; ``done(visit, reusable)`` frees it. A slot's date advances one day per visit; after
    ``horizon`` days, or when the visit is not ``reusable`` (the server's state is unknown), the
    slot gets the next generation: a new player id, from day 0.
    """

    def __init__(self, players: int, prefix: str, horizon: int = HORIZON, start: dt.date = START) -> None:
        if players < 1 or horizon < 1:
            raise ValueError("players >= 1 and horizon >= 1")
        self.prefix, self.horizon = prefix, horizon
        self._dates = [(start + dt.timedelta(days=d)).isoformat() for d in range(horizon)]
        self._free: deque[int] = deque(range(players))
        self._state: dict[int, tuple[int, int]] = {}  # slot -> (generation, day) of its next visit
        self._busy: dict[int, Visit] = {}
        self.slots = players
        self.retired = 0

    @property
    def in_flight(self) -> int:
        return len(self._busy)

    def take(self) -> Visit:
        if self._free:
            slot = self._free.popleft()
        else:
            slot, self.slots = self.slots, self.slots + 1
        generation, day = self._state.get(slot, (0, 0))
        visit = self._busy[slot] = Visit(slot, generation, day, f"{self.prefix}g{generation}s{slot}",
                                         self._dates[day])
        return visit

    def done(self, visit: Visit, reusable: bool = True) -> None:
        if self._busy.get(visit.slot) != visit:
            raise ValueError(f"{visit} is not in flight")
        del self._busy[visit.slot]
        generation, day = visit.generation, visit.day + 1
        if not reusable:
            self.retired += 1
        if day >= self.horizon or not reusable:
            generation, day = generation + 1, 0
        self._state[visit.slot] = (generation, day)
        self._free.append(visit.slot)


# --- the client side: one generator (process) ---------------------------------------------------


class _Pool:
    """Keep-alive connections (``app.bench.Connection``), one request at a time each, at most
    ``size``; a new one is opened only when none is idle. Reuse is FIFO (the connection idle
    longest goes next), so requests spread over every open connection, and so over every worker
    of a multi-worker server (the kernel hands each connection to one worker); one idle longer
    than ``IDLE_S`` is replaced (uvicorn closes a connection idle for 5 s)."""

    IDLE_S = 3.0

    def __init__(self, host: str, port: int, key: str, size: int) -> None:
        self.host, self.port, self.key, self.size = host, port, key, size
        self._sem = asyncio.Semaphore(size)
        self._idle: deque[tuple[Connection, float]] = deque()
        self.opened = 0

    async def warm(self, n: int) -> None:
        """Open up to ``n`` connections now (so the first requests spread over the workers)."""
        n = min(n, self.size) - len(self._idle)
        conns = await asyncio.gather(*(self.acquire() for _ in range(max(0, n))))
        for conn in conns:
            self.release(conn, True)

    async def acquire(self) -> Connection:
        await self._sem.acquire()
        try:
            now = time.monotonic()
            while self._idle:
                conn, last = self._idle.popleft()
                if now - last < self.IDLE_S:
                    return conn
                conn.close()
            reader, writer = await asyncio.open_connection(self.host, self.port)
            self.opened += 1
            return Connection(reader, writer, self.key)
        except BaseException:
            self._sem.release()
            raise

    def release(self, conn: Connection, reusable: bool) -> None:
        if reusable:
            self._idle.append((conn, time.monotonic()))
        else:
            conn.close()
        self._sem.release()

    def close(self) -> None:
        for conn, _ in self._idle:
            conn.close()
        self._idle.clear()


class _Record:
    """Raw records of one generator's share of a phase (plain types: they cross processes)."""

    def __init__(self) -> None:
        self.lat: dict[str, list[float]] = {"next_arm": [], "reward": [], "cycle": []}
        self.shed_send: list[float] = []  # 503/429: seconds from the request's send to its answer
        self.shed_intended: list[float] = []  # ... and from the cycle's intended send time
        self.shed_problem_json = 0
        self.send_lag: list[float] = []  # how late cycles started (the generator's own lag)
        self.statuses: Counter[str] = Counter()
        self.problems: Counter[str] = Counter()
        self.examples: dict[str, list[Any]] = {}
        self.scheduled = 0
        self.completed = 0

    def problem(self, status: int, payload: bytes) -> bool:
        try:
            body = json.loads(payload)
        except ValueError:
            body = None
        code = body.get("code") if isinstance(body, dict) else None
        key = f"{status} {code or '(no problem body)'}"
        self.problems[key] += 1
        examples = self.examples.setdefault(key, [])
        if len(examples) < 3:
            examples.append(body if body is not None else payload[:300].decode(errors="replace"))
        return isinstance(body, dict) and body.get("status") == status and "type" in body


_OK, _REFUSED, _LOST = "ok", "refused", "lost"


class LoadWorker:
    """One generator: its own connections and players, and its share of each phase's schedule."""

    def __init__(self, url: str, key: str, options: LoadOptions, index: int = 0, workers: int = 1,
                 tag: str = "") -> None:
        parts = urlsplit(url)
        if parts.scheme != "http" or parts.hostname is None:
            raise ValueError(f"the load generator speaks plain http: {url!r}")
        o = self.o = options
        self.index, self.workers = index, workers

        def share(total: int) -> int:
            return max(1, total // workers + (1 if index < total % workers else 0))

        self.max_in_flight = share(o.max_in_flight)
        self.schedule = Schedule(share(o.players), f"L{tag}w{index}")
        self.pool = _Pool(parts.hostname, parts.port or 80, key, share(o.connections))

    def close(self) -> None:
        self.pool.close()

    async def run_phase(self, rate: float, seconds: float, t0: float, grace: float) -> dict[str, Any]:
        """Send cycles ``index, index + workers, ...`` of the schedule ``t0 + i / rate`` (the
        monotonic clock, shared by processes) of ``int(rate * seconds)`` cycles; wait up to
        ``grace`` s after the last for stragglers, then cut them off."""
        rec = _Record()
        n = max(1, int(rate * seconds))
        # Enough warm connections for the rate at ~20 ms a request, spread over the workers.
        await self.pool.warm(max(4, min(64, int(rate / self.workers * 0.02 * 2) + 4)))
        cpu0 = time.process_time()
        tasks: set[asyncio.Task[None]] = set()
        for i in range(self.index, n, self.workers):
            intended = t0 + i / rate
            delay = intended - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            rec.scheduled += 1
            if len(tasks) >= self.max_in_flight:
                rec.statuses["client_overflow"] += 1  # bounded memory: the cycle is counted as failed
                continue
            task = asyncio.create_task(self._cycle(rec, i, intended))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        send_end = time.monotonic()
        if tasks:
            _, pending = await asyncio.wait(set(tasks), timeout=grace)
            if pending:
                rec.statuses["unfinished"] += len(pending)
                for t in pending:
                    t.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
        end = time.monotonic()
        return {
            "scheduled": rec.scheduled, "completed": rec.completed, "lat": rec.lat,
            "shed_send": rec.shed_send, "shed_intended": rec.shed_intended,
            "shed_problem_json": rec.shed_problem_json, "send_lag": rec.send_lag,
            "statuses": dict(rec.statuses), "problems": dict(rec.problems), "examples": rec.examples,
            "t0": t0, "send_end": send_end, "end": end, "cpu_s": time.process_time() - cpu0,
            "players": self.schedule.slots, "retired_players": self.schedule.retired,
            "connections_opened": self.pool.opened, "pid": os.getpid(),
        }

    async def _call(self, rec: _Record, kind: str, path: str, body: bytes, since: float) -> tuple[str, Any]:
        try:
            conn = await asyncio.wait_for(self.pool.acquire(), self.o.timeout)
        except TimeoutError:
            # Never sent: every connection was busy for the whole timeout (a client-side queue).
            rec.statuses["client_queue_timeout"] += 1
            return _LOST, None
        except OSError as exc:
            rec.statuses[f"connect_{type(exc).__name__}"] += 1
            return _LOST, None
        sent = time.monotonic()
        reusable = False
        try:
            status, payload = await asyncio.wait_for(conn.request("POST", path, body), self.o.timeout)
            reusable = True
        except TimeoutError:
            rec.statuses["timeout"] += 1
            return _LOST, None
        except (OSError, EOFError, ValueError, asyncio.LimitOverrunError) as exc:  # EOFError: IncompleteRead
            rec.statuses[type(exc).__name__] += 1
            return _LOST, None
        finally:
            self.pool.release(conn, reusable)
        now = time.monotonic()
        rec.statuses[str(status)] += 1
        if status >= 400:
            is_problem = rec.problem(status, payload)
            if status in _SHED:
                rec.shed_send.append(now - sent)
                rec.shed_intended.append(now - since)
                rec.shed_problem_json += is_problem
            return _REFUSED, status
        rec.lat[kind].append(now - since)
        return _OK, payload

    async def _cycle(self, rec: _Record, i: int, intended: float) -> None:
        visit = self.schedule.take()
        rec.send_lag.append(time.monotonic() - intended)
        reusable = False
        try:
            outcome, answer = await self._call(rec, "next_arm", f"/players/{visit.player}/next-arm",
                                               b'{"date":"%s"}' % visit.date.encode(), intended)
            # A shed request did nothing, so the player is still in a known state; any other
            # refusal (or no answer) retires it.
            reusable = outcome == _OK or answer in _SHED
            if outcome != _OK:
                return
            dec = json.loads(answer)
            start = time.monotonic()
            steps = 4000 + 1500 * int(dec["arm"]["index"]) + (i * 7919) % 3000
            outcome, answer = await self._call(
                rec, "reward", f"/players/{visit.player}/rewards",
                b'{"decision_id":"%s","steps":%d}' % (dec["decision_id"].encode(), steps), start)
            reusable = outcome == _OK or answer in _SHED
            if outcome == _OK:
                rec.completed += 1
                rec.lat["cycle"].append(time.monotonic() - intended)
        finally:  # also when cut off (cancelled): then reusable is False
            self.schedule.done(visit, reusable)


def _generator_main(pipe: Pipe, url: str, key: str, options: dict[str, Any], index: int, workers: int,
                    tag: str) -> None:
    """A generator process: runs the phases the orchestrator sends over ``pipe``."""
    options["overload"] = tuple(options["overload"])
    worker_options = LoadOptions(**options)

    async def serve() -> None:
        worker = LoadWorker(url, key, worker_options, index, workers, tag)
        loop = asyncio.get_running_loop()
        try:
            while True:
                try:
                    cmd = await loop.run_in_executor(None, pipe.recv)
                except EOFError:  # the orchestrator is gone
                    return
                if cmd[0] != "phase":
                    return
                try:
                    pipe.send(("ok", await worker.run_phase(*cmd[1:])))
                except Exception:
                    pipe.send(("error", traceback.format_exc()))
        finally:
            worker.close()

    try:
        import uvloop

        uvloop.run(serve())
    except ImportError:
        asyncio.run(serve())


class _Generators:
    """The generator: in this process (``generators=0``) or in spawned processes."""

    def __init__(self, url: str, key: str, options: LoadOptions, tag: str) -> None:
        self.o = options
        self.local: LoadWorker | None = None
        self.procs: list[Any] = []
        self.pipes: list[Pipe] = []
        if options.generators == 0:
            self.local = LoadWorker(url, key, options, 0, 1, tag)
            return
        ctx = multiprocessing.get_context("spawn")
        for i in range(options.generators):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_generator_main, name=f"stride-load-{i}", daemon=True,
                               args=(child, url, key, asdict(options), i, options.generators, tag))
            proc.start()
            child.close()
            self.procs.append(proc)
            self.pipes.append(parent)

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs if p.pid is not None] if self.procs else [os.getpid()]

    def start_delay(self) -> float:
        return 0.05 if self.local is not None else 0.3  # every process starts on the same schedule

    async def phase(self, rate: float, seconds: float, grace: float, t0: float) -> list[dict[str, Any]]:
        if self.local is not None:
            return [await self.local.run_phase(rate, seconds, t0, grace)]
        for pipe in self.pipes:
            pipe.send(("phase", rate, seconds, t0, grace))
        wait = seconds + grace + 120.0
        return list(await asyncio.gather(*(_receive(p, wait) for p in self.pipes)))

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
        for pipe in self.pipes:
            with contextlib.suppress(OSError):
                pipe.send(("stop",))
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)


async def _receive(pipe: Pipe, timeout: float) -> dict[str, Any]:
    """The next report of a generator process (waiting on the loop, so it can be cancelled)."""
    loop = asyncio.get_running_loop()
    ready = loop.create_future()
    loop.add_reader(pipe.fileno(), lambda: ready.done() or ready.set_result(None))
    try:
        await asyncio.wait_for(ready, timeout)
    except TimeoutError:
        raise RuntimeError(f"a generator process did not report within {timeout:.0f} s") from None
    finally:
        loop.remove_reader(pipe.fileno())
    status, payload = pipe.recv()
    if status != "ok":
        raise RuntimeError(f"a generator process failed:\n{payload}")
    return payload  # type: ignore[no-any-return]


# --- the orchestrator: phases, CPU and memory ----------------------------------------------------


def _pcts(values: Iterable[float], qs: Iterable[float] = (50, 95, 99)) -> dict[str, float | int | None]:
    """n, pXX and max in milliseconds of values in seconds."""
    arr = np.asarray(list(values), dtype=np.float64)
    out: dict[str, float | int | None] = {"n": int(arr.size)}
    out.update(percentiles(arr, qs))
    out["max"] = None if arr.size == 0 else round(float(arr.max()) * 1000.0, 3)
    return out


@dataclass
class PhaseResult:
    name: str
    offered_rate: float
    seconds: float
    scheduled: int = 0
    completed: int = 0
    requests: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    problems: Counter[str] = field(default_factory=Counter)  # "503 overloaded": count
    problem_examples: dict[str, list[Any]] = field(default_factory=dict)
    latency_ms: dict[str, dict[str, float | int | None]] = field(default_factory=dict)
    shed_latency_ms: dict[str, float | int | None] = field(default_factory=dict)  # from the send
    shed_latency_from_intended_ms: dict[str, float | int | None] = field(default_factory=dict)
    shed_problem_json: int = 0
    send_lag_ms: dict[str, float | int | None] = field(default_factory=dict)
    achieved_cycles_per_s: float = 0.0
    achieved_requests_per_s: float = 0.0
    errors: int = 0
    server: dict[str, Any] = field(default_factory=dict)
    generator: dict[str, Any] = field(default_factory=dict)
    database: dict[str, Any] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["statuses"] = dict(sorted(self.statuses.items()))
        d["problems"] = dict(sorted(self.problems.items()))
        return d


def _merge(name: str, rate: float, raws: list[dict[str, Any]]) -> PhaseResult:
    t0 = min(r["t0"] for r in raws)
    send_end = max(r["send_end"] for r in raws)
    end = max(r["end"] for r in raws)
    res = PhaseResult(name, rate, round(end - t0, 3))
    lat: dict[str, list[float]] = {"next_arm": [], "reward": [], "cycle": []}
    shed_send: list[float] = []
    shed_intended: list[float] = []
    lag: list[float] = []
    for r in raws:
        res.scheduled += r["scheduled"]
        res.completed += r["completed"]
        res.statuses.update(r["statuses"])
        res.problems.update(r["problems"])
        res.shed_problem_json += r["shed_problem_json"]
        for k, v in r["examples"].items():
            res.problem_examples.setdefault(k, []).extend(v[: max(0, 3 - len(res.problem_examples.get(k, [])))])
        for k in lat:
            lat[k] += r["lat"][k]
        shed_send += r["shed_send"]
        shed_intended += r["shed_intended"]
        lag += r["send_lag"]
    res.requests = sum(v for k, v in res.statuses.items() if k.isdigit())
    res.errors = sum(v for k, v in res.statuses.items() if not k.startswith("2"))
    res.latency_ms = {k: _pcts(v) for k, v in lat.items()}
    res.shed_latency_ms = _pcts(shed_send)
    res.shed_latency_from_intended_ms = _pcts(shed_intended)
    res.send_lag_ms = _pcts(lag)
    span = max(end - t0, send_end - t0, 1e-9)  # completions that straggle past the window count too
    res.achieved_cycles_per_s = round(res.completed / span, 1)
    res.achieved_requests_per_s = round(res.requests / span, 1)
    res.generator = {
        "processes": len(raws),
        "cpu_percent": round(sum(r["cpu_s"] for r in raws) / span * 100.0, 1),  # 100 = one core
        "cpu_percent_per_process": [round(r["cpu_s"] / span * 100.0, 1) for r in raws],
        "players": sum(r["players"] for r in raws),
        "retired_players": sum(r["retired_players"] for r in raws),
        "connections_opened": sum(r["connections_opened"] for r in raws),
    }
    return res


def _run_queue_wait_s(pids: list[int]) -> float:
    """Seconds the main threads of ``pids`` (the event loops) spent runnable but waiting for a
    CPU (/proc/<pid>/schedstat): CPU time they wanted and the machine's other processes had."""
    total = 0
    for pid in pids:
        with contextlib.suppress(OSError, ValueError, IndexError):
            total += int(Path(f"/proc/{pid}/schedstat").read_text().split()[1])
    return total / 1e9


@dataclass(frozen=True)
class _Sample:
    at: float
    server: ProcSample | None
    server_wait_s: float
    database: dict[int, float]  # CPU seconds per PostgreSQL process
    orchestrator: float  # this process's CPU seconds
    machine: tuple[float, float, float]  # busy, nice and total CPU ticks of /proc/stat


def _machine_ticks() -> tuple[float, float, float]:
    try:
        fields = [float(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return (0.0, 0.0, 0.0)
    total = sum(fields[:8])
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    return (total - idle, fields[1], total)


def _postgres_pids() -> list[int]:
    """Every process named ``postgres`` (the cluster's backends serve only this run when quiet)."""
    out = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                if Path(entry.path, "comm").read_text().strip() == "postgres":
                    out.append(int(entry.name))
    return out


def _sample(root_pid: int | None, postgres: bool) -> _Sample:
    pids = process_tree(root_pid) if root_pid else []
    server = sample_processes(pids) if root_pid else None
    db = {pid: sample_processes([pid]).cpu_s for pid in _postgres_pids()} if postgres else {}
    return _Sample(time.monotonic(), server, _run_queue_wait_s(pids), db, time.process_time(), _machine_ticks())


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


def _resources(samples: list[_Sample], res: PhaseResult) -> None:
    first, last = samples[0], samples[-1]
    span = max(last.at - first.at, 1e-9)
    if first.server is not None and last.server is not None:
        res.server = _server_stats([s.server for s in samples if s.server is not None])
        # CPU time the server's event loops wanted but did not get (other processes had it).
        res.server["run_queue_wait_percent"] = round((last.server_wait_s - first.server_wait_s) / span * 100, 1)
    if last.database:  # backends that started during the phase count in full
        cpu = sum(v - first.database.get(pid, 0.0) for pid, v in last.database.items())
        res.database = {"cpu_percent": round(max(0.0, cpu) / span * 100, 1), "processes": len(last.database),
                        "note": "every process named postgres on the machine"}
    res.generator["orchestrator_cpu_percent"] = round((last.orchestrator - first.orchestrator) / span * 100, 1)
    busy, nice, total = (b - a for a, b in zip(first.machine, last.machine, strict=True))
    if total > 0:
        cpus = os.cpu_count() or 1
        res.machine = {"cpus": cpus, "busy_percent": round(busy / total * cpus * 100, 1),
                       "nice_percent": round(nice / total * cpus * 100, 1)}


def _event_loops(root_pid: int | None) -> list[int]:
    """The server's processes that run an event loop: uvicorn itself with one worker, else its
    workers (not the supervisor, nor multiprocessing's resource tracker)."""
    if not root_pid:
        return []
    tree = process_tree(root_pid)
    if len(tree) == 1:
        return tree
    out = []
    for pid in tree[1:]:
        with contextlib.suppress(OSError):
            if b"resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.append(pid)
    return out


class _StateProbe:
    """Every 10 ms, in a thread: is each server process's main thread (its event loop) runnable?

    A loop that is runnable (state R: running, or waiting for a CPU) nearly all the time is
    saturated, whatever share of a CPU the machine's other processes leave it."""

    def __init__(self, pids: list[int], start: float) -> None:
        self.pids, self.start = pids, start
        self.counts = {pid: [0, 0] for pid in pids}  # pid -> [runnable samples, samples]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stride-load-probe", daemon=True)

    def _run(self) -> None:
        self._stop.wait(max(0.0, self.start - time.monotonic()))
        while not self._stop.wait(0.01):
            for pid in self.pids:
                with contextlib.suppress(OSError, ValueError):
                    stat = Path(f"/proc/{pid}/stat").read_text()
                    c = self.counts[pid]
                    c[0] += stat[stat.rindex(")") + 2] == "R"
                    c[1] += 1

    def __enter__(self) -> _StateProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def percents(self) -> list[float]:
        return [round(100.0 * r / n, 1) for r, n in self.counts.values() if n]


class _Run:
    def __init__(self, gens: _Generators, options: LoadOptions, root_pid: int | None, postgres: bool) -> None:
        self.gens, self.o, self.root_pid, self.postgres = gens, options, root_pid, postgres

    async def phase(self, name: str, rate: float, seconds: float, grace: float | None = None) -> PhaseResult:
        grace = self.o.timeout * 2 + 1 if grace is None else grace
        t0 = time.monotonic() + self.gens.start_delay()
        samples: list[_Sample] = []
        stop = asyncio.Event()

        async def sampler() -> None:  # from the first intended send on, not the set-up before it
            await asyncio.sleep(max(0.0, t0 - time.monotonic()))
            samples.append(_sample(self.root_pid, self.postgres))
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 1.0)
                samples.append(_sample(self.root_pid, self.postgres))

        task = asyncio.create_task(sampler())
        with _StateProbe(_event_loops(self.root_pid), t0) as probe:
            try:
                raws = await self.gens.phase(rate, seconds, grace, t0)
            finally:
                stop.set()
                await task
        res = _merge(name, rate, raws)
        _resources(samples, res)
        if res.server and probe.percents():
            res.server["loop_runnable_percent"] = probe.percents()
        return res


def _keeps_up(p: PhaseResult, o: LoadOptions) -> bool:
    p99 = p.latency_ms["cycle"].get("p99")
    return (
        p.completed >= 0.95 * p.scheduled
        and p.errors <= 0.01 * max(p.scheduled, 1)
        and p99 is not None and p99 <= o.keep_up_p99_ms
    )


def _step_view(p: PhaseResult) -> dict[str, Any]:
    lag_p99 = p.send_lag_ms.get("p99")
    per_proc = p.generator.get("cpu_percent_per_process") or [0.0]
    return {
        "offered_cycles_per_s": p.offered_rate,
        "achieved_cycles_per_s": p.achieved_cycles_per_s,
        "cycle_p99_ms": p.latency_ms["cycle"].get("p99"),
        "errors": p.errors,
        "server_cpu_percent": p.server.get("cpu_percent"),
        "server_run_queue_wait_percent": p.server.get("run_queue_wait_percent"),
        "server_loop_runnable_percent": p.server.get("loop_runnable_percent"),
        "generator_cpu_percent": p.generator.get("cpu_percent"),
        "database_cpu_percent": p.database.get("cpu_percent"),
        "machine_busy_percent": p.machine.get("busy_percent"),
        "generator_send_lag_p99_ms": lag_p99,
        # The generator cannot be what limits the step if it starts its cycles on time and has
        # CPU to spare.
        "generator_limited": bool((lag_p99 is not None and lag_p99 > 50.0) or max(per_proc) > 90.0),
    }


def _log(o: LoadOptions, text: str) -> None:
    if o.progress:
        print(text, file=sys.stderr, flush=True)


def _experiment_config() -> Any:
    """The pattern simulator's epsilon-greedy + regression cell with forced exploration."""
    from app.bandit import BanditConfig, EGreedyConfig, RegressionOracleConfig
    from sim.simulators import ARM_VALUES

    return BanditConfig(arm_values=ARM_VALUES, strategy=EGreedyConfig(epsilon=0.03),
                        oracle=RegressionOracleConfig.model_validate({}), forced_pulls=4)


async def run_load(url: str, admin_key: str, options: LoadOptions, root_pid: int | None = None,
                   postgres: bool = False) -> dict[str, Any]:
    """Ramp, sustained and overload phases against the server at ``url``."""
    async with StrideClient(url, key=admin_key, concurrency=4) as admin:
        exp = await admin.create_experiment(
            experiment_body(f"load {secrets.token_hex(4)}", _experiment_config(), seed=1))
        key = await admin.create_key(int(exp["id"]), label="load")
    o = options
    gens = _Generators(url, key, o, secrets.token_hex(3))
    run = _Run(gens, o, root_pid, postgres)
    ramp: list[dict[str, Any]] = []
    overload: list[PhaseResult] = []
    try:
        await run.phase("warmup", o.start_rate, o.warmup)
        pause = min(2.0, 2 * o.step_duration)
        ceiling, best, saturated = 0.0, None, None
        ok_rate, bad_rate = 0.0, math.inf
        rate = o.start_rate
        refining = 0
        for _ in range(64):  # bounded: the rate grows geometrically to max_rate, then a few bisections
            p = await run.phase(f"ramp@{rate:g}", rate, o.step_duration, grace=max(2.0, o.step_duration))
            ok = _keeps_up(p, o)
            ramp.append({**p.as_dict(), "keeps_up": ok})
            _log(o, f"  ramp {rate:7.1f}/s: {p.achieved_cycles_per_s:7.1f} cycles/s, p99 "
                    f"{p.latency_ms['cycle'].get('p99')} ms, errors {p.errors}, server CPU "
                    f"{p.server.get('cpu_percent')}% (+{p.server.get('run_queue_wait_percent')}% waiting; loop "
                    f"runnable {p.server.get('loop_runnable_percent')}%), "
                    f"generator CPU {p.generator.get('cpu_percent')}%, machine {p.machine.get('busy_percent')}% "
                    f"-> {'ok' if ok else 'saturated'}")
            if ok:
                ok_rate = max(ok_rate, rate)
                if p.achieved_cycles_per_s > ceiling:
                    ceiling, best = p.achieved_cycles_per_s, p
            else:
                bad_rate = min(bad_rate, rate)
                if saturated is None or rate < saturated.offered_rate:
                    saturated = p
                await asyncio.sleep(pause)  # let the saturated step's backlog clear
            if bad_rate == math.inf:
                if rate >= o.max_rate:
                    break
                rate = min(o.max_rate, rate * o.ramp_factor)
                continue
            if ok_rate <= 0:  # the first step was already too fast: step down
                if rate / o.ramp_factor < 1.0:
                    break
                rate = round(rate / o.ramp_factor, 1)
                continue
            if refining >= o.refine:
                break
            refining += 1
            rate = round(math.sqrt(ok_rate * bad_rate), 1)
        if ceiling <= 0:
            ceiling = o.start_rate / o.ramp_factor
        await asyncio.sleep(1.0)
        sustained_rate = round(o.sustain_fraction * ceiling, 1)
        s = await run.phase("sustained", sustained_rate, o.duration)
        _log(o, f"  sustained {sustained_rate}/s for {o.duration:g} s: p99 {s.latency_ms['next_arm'].get('p99')} ms "
                f"(next-arm), errors {s.errors}, server CPU {s.server.get('cpu_percent')}%")
        for m in o.overload:
            await asyncio.sleep(pause)
            p = await run.phase(f"overload x{m:g}", round(m * ceiling, 1), o.step_duration, grace=o.timeout + 2)
            overload.append(p)
            _log(o, f"  overload x{m:g} ({p.offered_rate}/s): statuses {dict(p.statuses)}, shed p99 "
                    f"{p.shed_latency_ms.get('p99')} ms")
    finally:
        gens.close()
    req_p99 = [s.latency_ms[k].get("p99") for k in ("next_arm", "reward")]
    summary: dict[str, Any] = {
        "ceiling_cycles_per_s": round(ceiling, 1),
        "ceiling_requests_per_s": round(2 * ceiling, 1),
        "ceiling_step": _step_view(best) if best is not None else None,
        "first_saturated_step": _step_view(saturated) if saturated is not None else None,
        "sustained_cycles_per_s": s.achieved_cycles_per_s,
        "sustained_requests_per_s": s.achieved_requests_per_s,
        "sustained_latency_ms": {k: s.latency_ms[k] for k in ("next_arm", "reward", "cycle")},
        "sustained_errors": s.errors,
        "sustained_problems": dict(s.problems),
        "server": s.server,
        "generator": s.generator,
        "database": s.database,
        "machine": s.machine,
        "targets": {
            "zero_errors_at_sustained": s.errors == 0,
            "p99_le_25ms_at_sustained": all(p is not None and p <= 25.0 for p in req_p99),
            "memory_flat": (s.server.get("rss_mb_per_min") is not None and abs(s.server["rss_mb_per_min"]) < 1.0)
            if s.server else None,
        },
        "overload": [_overload_view(p, m) for p, m in zip(overload, o.overload, strict=False)],
    }
    if overload:
        views = summary["overload"]
        summary["targets"]["overload_no_timeouts"] = all(v["timeouts"] + v["client_queue_timeouts"] == 0
                                                         for v in views)
        summary["targets"]["overload_sheds_fast"] = all(
            v["shed_503"] + v["shed_429"] > 0 and (v["shed_latency_ms"]["p99"] or 0.0) <= 100.0 for v in views)
    return {
        "options": asdict(o),
        "summary": summary,
        "ramp": ramp,
        "sustained": s.as_dict(),
        "overload": [p.as_dict() for p in overload],
    }


def _overload_view(p: PhaseResult, multiple: float) -> dict[str, Any]:
    st = p.statuses
    shed = st.get("503", 0) + st.get("429", 0)
    timeouts, queued = st.get("timeout", 0), st.get("client_queue_timeout", 0)
    answered_2xx = sum(v for k, v in st.items() if k.startswith("2"))
    return {
        "multiple": multiple,
        "offered_cycles_per_s": p.offered_rate,
        "scheduled_cycles": p.scheduled,
        "completed_cycles": p.completed,
        "answers": p.requests,
        "answered_2xx": answered_2xx,
        "shed_503": st.get("503", 0),
        "shed_429": st.get("429", 0),
        "shed_problem_json": p.shed_problem_json,
        "shed_latency_ms": p.shed_latency_ms,
        "shed_latency_from_intended_ms": p.shed_latency_from_intended_ms,
        "latency_2xx_ms": {k: p.latency_ms[k] for k in ("next_arm", "reward")},
        "timeouts": timeouts,
        "client_queue_timeouts": queued,
        "unfinished": st.get("unfinished", 0),
        "other_errors": p.errors - shed - timeouts - queued - st.get("unfinished", 0),
        "statuses": dict(sorted(st.items())),
        "problems": dict(sorted(p.problems.items())),
        "server_cpu_percent": p.server.get("cpu_percent"),
        "generator_cpu_percent": p.generator.get("cpu_percent"),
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
    runs: list[dict[str, Any]] = []
    failures: list[str] = []
    meta = {"cpus": os.cpu_count(), "note": "load generator and server share this machine's CPUs",
            "server_env": server_env or {}, "load_average_at_start": _loadavg()}
    if url is not None:
        if not admin_key:
            raise ValueError("--url needs --admin-key")
        runs.append({"backend": url, **asyncio.run(run_load(url, admin_key, options))})
        return {"machine": meta, "runs": runs, "failures": failures}
    admin_pg = postgres_url.rsplit("/", 1)[0] + "/postgres"
    for spec in backends:
        name, workers = _parse_backend(spec)
        label = f"{name}:{workers}"
        _log(options, f"load: {label}")
        try:
            with contextlib.ExitStack() as stack:
                db_url = stack.enter_context(temporary_postgres(admin_pg)) if name == "postgres" else None
                server = stack.enter_context(ServerProcess(db_url, workers=workers, env=server_env))
                try:
                    out = asyncio.run(run_load(server.url, server.admin_key, options, server.root_pid,
                                               postgres=name == "postgres"))
                except Exception as exc:
                    raise RuntimeError(f"{exc}\nserver log:\n{server.log_tail(2000)}") from exc
            runs.append({"backend": label, "workers": workers, **out})
        except Exception as exc:
            failures.append(f"{label}: {type(exc).__name__}: {exc}")
            runs.append({"backend": label, "workers": workers, "error": f"{type(exc).__name__}: {exc}"})
    return {"machine": meta, "runs": runs, "failures": failures}


def _loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return None
