"""Service benchmark: ``python -m app.bench [--backend sqlite|postgres|both] [--seconds 10] [--repeat 3]``.

In one run it starts, each as its own uvicorn process on loopback:

- the baseline: a bare FastAPI ``async def`` endpoint returning a small pydantic model
  (``app.bench:baseline_app``);
- the service (``app.main:app``) on a fresh SQLite file or a fresh PostgreSQL database,

and drives each with a closed loop of ``--connections`` (16) keep-alive HTTP/1.1 connections from
this process (a minimal asyncio client, so the load generator costs little of the shared CPU).
The service load is next-arm + reward cycles for ``--players`` (1,000) players, day after day.
It reports requests/s, cycles/s, latency percentiles, the ratio to the baseline, and the CPU time
of the bandit computation alone at 1,000 days of history for every strategy/oracle pair.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Awaitable, Callable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel

from app.main import telemetry_config

ROOT = Path(__file__).resolve().parents[1]

# --- the baseline app ---------------------------------------------------------------------------


class Item(BaseModel):
    id: int
    name: str
    value: float


# The same FastAPI settings as the service (native OpenTelemetry off, as STRIDE_OPENTELEMETRY's
# default), so the ratio compares the service's own work, not a configuration difference.
baseline_app = FastAPI(telemetry=telemetry_config(False))


@baseline_app.get("/item")
async def item() -> Item:
    return Item(id=1, name="baseline", value=0.5)


# --- a minimal HTTP/1.1 keep-alive client ------------------------------------------------------


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, auth: str | None) -> None:
        self.reader, self.writer = reader, writer
        self.auth = f"Authorization: Bearer {auth}\r\n" if auth else ""

    @classmethod
    async def open(cls, port: int, auth: str | None = None) -> Connection:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        return cls(reader, writer, auth)

    async def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, bytes]:
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{self.auth}"
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode() + b"\r\n" + (body or b""))
        raw = await self.reader.readuntil(b"\r\n\r\n")
        status = int(raw[9:12])
        length = 0
        for line in raw.split(b"\r\n")[1:]:
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
                break
        payload = await self.reader.readexactly(length) if length else b""
        return status, payload

    def close(self) -> None:
        self.writer.close()


@dataclass
class Stats:
    latencies: list[float] = field(default_factory=list)
    errors: dict[int, int] = field(default_factory=dict)
    cycles: int = 0

    def add(self, status: int, seconds: float) -> None:
        self.latencies.append(seconds)
        if status >= 400:
            self.errors[status] = self.errors.get(status, 0) + 1


def _pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def _summary(stats: Stats, seconds: float) -> dict[str, Any]:
    n = len(stats.latencies)
    return {
        "requests": n,
        "rps": n / seconds,
        "cycles_per_s": stats.cycles / seconds,
        "p50_ms": _pct(stats.latencies, 0.50) * 1000,
        "p90_ms": _pct(stats.latencies, 0.90) * 1000,
        "p99_ms": _pct(stats.latencies, 0.99) * 1000,
        "max_ms": max(stats.latencies, default=float("nan")) * 1000,
        "errors": stats.errors,
    }


async def _closed_loop(
    port: int,
    auth: str | None,
    connections: int,
    seconds: float,
    warmup: float,
    work: Callable[[int, Connection, Stats, Callable[[], bool]], Awaitable[None]],
) -> dict[str, Any]:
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
        return _summary(stats, time.perf_counter() - start)
    finally:
        for c in conns:
            c.close()


async def _baseline_work(_: int, conn: Connection, stats: Stats, done: Callable[[], bool]) -> None:
    while not done():
        t0 = time.perf_counter()
        status, _body = await conn.request("GET", "/item")
        stats.add(status, time.perf_counter() - t0)


class CycleLoad:
    """Connection i serves players i, i + C, i + 2C, ...; every player gets day d before day d + 1."""

    def __init__(self, players: int, connections: int) -> None:
        self.players = [[f"bench-{p}" for p in range(i, players, connections)] for i in range(connections)]
        self.next = [(1, 0) for _ in range(connections)]  # (day, index into the connection's players)
        self.start = dt.date(2025, 1, 1)

    def max_day(self) -> int:
        return max(d for d, _ in self.next)

    async def work(self, i: int, conn: Connection, stats: Stats, done: Callable[[], bool]) -> None:
        players = self.players[i]
        day, k = self.next[i]
        while not done():
            pid = players[k]
            date = (self.start + dt.timedelta(days=day - 1)).isoformat()
            t0 = time.perf_counter()
            status, body = await conn.request(
                "POST", f"/players/{pid}/next-arm", f'{{"date":"{date}"}}'.encode()
            )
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


# --- processes -----------------------------------------------------------------------------------


def _free_port() -> int:
    with closing(socket.socket()) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def _uvicorn(target: str, env: dict[str, str], workers: int = 1) -> Iterator[int]:
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        target,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--no-access-log",
        "--log-level",
        "warning",
        "--loop",
        "uvloop",
        "--http",
        "httptools",
        "--workers",
        str(workers),
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"{target} exited with {proc.returncode}")
            try:
                with closing(socket.create_connection(("127.0.0.1", port), timeout=0.5)):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{target} did not start") from None
                time.sleep(0.1)
        yield port
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _service_env(
    database_url: str, admin_key: str, data_dir: Path, settings: list[str] | None = None
) -> dict[str, str]:
    """The service's environment: this one without STRIDE_ settings, plus ``settings`` (K=V)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
    for item in settings or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--setting expects NAME=VALUE, got {item!r}")
        env["STRIDE_" + key.upper().removeprefix("STRIDE_")] = value
    env.update(STRIDE_DATABASE_URL=database_url, STRIDE_ADMIN_KEY=admin_key, STRIDE_DATA_DIR=str(data_dir))
    return env


async def _setup_experiment(port: int, admin_key: str) -> str:
    conn = await Connection.open(port, admin_key)
    try:
        body = {
            "name": "bench",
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


@contextmanager
def _database(backend: str, postgres_url: str, workdir: Path) -> Iterator[str]:
    if backend == "sqlite":
        yield f"sqlite:///{workdir / 'bench.db'}"
        return
    import psycopg
    from sqlalchemy.engine import make_url

    base = make_url(postgres_url)
    name = f"stride_bench_{uuid.uuid4().hex[:10]}"
    admin = psycopg.conninfo.make_conninfo(
        host=base.host or "127.0.0.1",
        port=base.port or 5432,
        user=base.username or "postgres",
        password=base.password or None,
        dbname=base.database or "postgres",
    )
    with psycopg.connect(admin, autocommit=True) as c:
        c.execute(f'CREATE DATABASE "{name}"')  # type: ignore[arg-type]
    try:
        yield base.set(database=name).render_as_string(hide_password=False)
    finally:
        with psycopg.connect(admin, autocommit=True) as c:
            c.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')  # type: ignore[arg-type]


@contextmanager
def _migrated(url: str) -> Iterator[str]:
    """Migrate before the server starts (several workers must not race to create the schema)."""
    from app.db.migrate import upgrade_head

    upgrade_head(url)
    yield url


# --- the bandit computation alone --------------------------------------------------------------


# Every strategy over every oracle, with Table 5's stationary-simulator parameters.
PAIRS: list[tuple[dict[str, Any], dict[str, Any]]] = [
    (strategy, oracle)
    for oracle in ({"kind": "mean"}, {"kind": "regression", "lags": 7})
    for strategy in (
        {"kind": "egreedy", "epsilon": 0.11},
        {"kind": "edecr", "epsilon": 0.7},
        {"kind": "ucb1", "c": 2500},
        {"kind": "ucbt"},
    )
]


def bandit_cpu(days: int = 1000, calls: int = 30) -> dict[str, dict[str, float]]:
    """CPU time (thread time) of one decision's bandit work (fold + decide) at ``days`` of history."""
    from app.repositories.players import LogRow, PlayerLog
    from app.services.experiments import compile_version
    from app.services.players import compute_decision

    start = dt.date(2020, 1, 1)
    log = PlayerLog.of(
        LogRow(t, start + dt.timedelta(days=t - 1), t % 3, None if t % 9 == 0 else 5000 + (t * 7919) % 3000)
        for t in range(1, days + 1)
    )
    out: dict[str, dict[str, float]] = {}
    for strategy, oracle in PAIRS:
        compiled = compile_version(
            1,
            1,
            {
                "arms": [
                    {"name": "A", "value": -0.2},
                    {"name": "B", "value": -0.1},
                    {"name": "C", "value": 0.0},
                ],
                "strategy": strategy,
                "oracle": oracle,
                "forced_pulls": 1,
                "seed": 0,
            },
        )
        compute_decision(compiled, "p", log)  # warm caches (t table)
        times = []
        for _ in range(calls):
            t0 = time.thread_time()
            compute_decision(compiled, "p", log)
            times.append(time.thread_time() - t0)
        out[f"{strategy['kind']}+{oracle['kind']}"] = {
            "median_ms": statistics.median(times) * 1000,
            "max_ms": max(times) * 1000,
        }
    return out


# --- main ----------------------------------------------------------------------------------------


def run(args: argparse.Namespace) -> dict[str, Any]:
    results: dict[str, Any] = {"config": vars(args).copy(), "cpu_count": os.cpu_count(), "runs": []}
    backends = ["sqlite", "postgres"] if args.backend == "both" else [args.backend]
    with tempfile.TemporaryDirectory(prefix="stride-bench-") as tmp:
        workdir = Path(tmp)
        env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
        with _uvicorn("app.bench:baseline_app", env) as base_port:
            for backend in backends:
                admin_key = "bench-admin-" + secrets.token_hex(8)
                with (
                    _database(backend, args.postgres_url, workdir) as url,
                    _migrated(url) as url,
                    _uvicorn("app.main:app", _service_env(url, admin_key, workdir / backend, args.setting), args.workers) as port,
                ):
                    client_key = asyncio.run(_setup_experiment(port, admin_key))
                    load = CycleLoad(args.players, args.connections)
                    for rep in range(args.repeat):
                        baseline = asyncio.run(
                            _closed_loop(
                                base_port, None, args.connections, args.seconds, args.warmup, _baseline_work
                            )
                        )
                        service = asyncio.run(
                            _closed_loop(
                                port, client_key, args.connections, args.seconds, args.warmup, load.work
                            )
                        )
                        run_ = {
                            "backend": backend,
                            "repeat": rep,
                            "baseline": baseline,
                            "service": service,
                            "ratio_rps": service["rps"] / baseline["rps"],
                            "ratio_cycles": service["cycles_per_s"] / baseline["rps"],
                            "day_reached": load.max_day(),
                        }
                        results["runs"].append(run_)
                        print(
                            f"[{backend} #{rep}] baseline {baseline['rps']:.0f} req/s (p99 {baseline['p99_ms']:.1f} ms)"
                            f" | service {service['rps']:.0f} req/s = {service['cycles_per_s']:.0f} cycles/s,"
                            f" p50 {service['p50_ms']:.1f} ms, p99 {service['p99_ms']:.1f} ms,"
                            f" errors {service['errors']} | ratio {run_['ratio_rps']:.1%} (requests),"
                            f" {run_['ratio_cycles']:.1%} (cycles) | day {run_['day_reached']}",
                            flush=True,
                        )
    summary: dict[str, Any] = {}
    for backend in backends:
        runs = [r for r in results["runs"] if r["backend"] == backend]
        summary[backend] = {
            "baseline_rps": statistics.median(r["baseline"]["rps"] for r in runs),
            "service_rps": statistics.median(r["service"]["rps"] for r in runs),
            "service_cycles_per_s": statistics.median(r["service"]["cycles_per_s"] for r in runs),
            "service_p99_ms": statistics.median(r["service"]["p99_ms"] for r in runs),
            "ratio_rps": statistics.median(r["ratio_rps"] for r in runs),
            "ratio_cycles": statistics.median(r["ratio_cycles"] for r in runs),
        }
    results["summary"] = summary
    results["bandit_cpu_at_1000_days"] = bandit_cpu()
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", choices=["sqlite", "postgres", "both"], default="both")
    p.add_argument(
        "--postgres-url",
        default=os.environ.get(
            "STRIDE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
        ),
    )
    p.add_argument("--players", type=int, default=1000)
    p.add_argument("--connections", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes of the service (baseline: 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a service setting, e.g. --setting MAX_QUEUE=0 (STRIDE_MAX_QUEUE); repeatable",
    )
    args = p.parse_args(argv)
    results = run(args)
    print("\nmedians over repeats:")
    for backend, s in results["summary"].items():
        print(
            f"  {backend}: baseline {s['baseline_rps']:.0f} req/s; service {s['service_rps']:.0f} req/s "
            f"({s['service_cycles_per_s']:.0f} cycles/s), p99 {s['service_p99_ms']:.1f} ms; "
            f"ratio {s['ratio_rps']:.1%} of baseline requests/s ({s['ratio_cycles']:.1%} in cycles)"
        )
    print("bandit CPU per decision at 1,000 days of history (fold + decide):")
    for combo, t in results["bandit_cpu_at_1000_days"].items():
        print(f"  {combo}: median {t['median_ms']:.2f} ms, max {t['max_ms']:.2f} ms")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
