"""The PostgreSQL floor of the service benchmark: the database round trips alone, no HTTP, no service.

    python -m sim.bench.pg_floor [--seconds 8] [--repeat 3] [--connections 16]

``python -m sim.bench`` compares the service's next-arm + reward requests with a bare FastAPI
endpoint on the same machine. This script measures, in the same run, what the PostgreSQL part of
those requests costs by itself: 16 asyncio psycopg connections (the service's driver) run the
service's round-trip pattern per cycle against a table shaped like ``decisions``,

    next-arm: BEGIN; SELECT the player's log; INSERT the decision; COMMIT
    reward:   BEGIN; UPDATE steps ... WHERE steps IS NULL; COMMIT

with the server's durability defaults (``synchronous_commit=on``). It reports the requests per
second of that loop, the ratio to the baseline, and the CPU per request of the PostgreSQL server
processes and of the driver (this process). Neither the driver nor the server can get cheaper
inside the service, so if ``(server + driver) CPU per request x the target rate`` exceeds the
machine's cores, the target is out of reach on this machine whatever the service does.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import statistics
import subprocess
import time
import uuid

import psycopg

from sim.bench.cli import FAST_UVICORN
from sim.bench.loop import baseline_work, closed_loop
from sim.harness.server import UvicornProcess


def _proc_cpu(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _server_cpu() -> float:
    """CPU seconds of every process of the PostgreSQL server's user (the server is local)."""
    out = subprocess.run(["pgrep", "-u", "postgres"], capture_output=True, text=True).stdout.split()
    total = 0.0
    for pid in out:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            total += _proc_cpu(int(pid))
    return total


async def _floor(dsn: str, connections: int, seconds: float) -> dict[str, float]:
    table = f"floor_{uuid.uuid4().hex[:8]}"
    async with await psycopg.AsyncConnection.connect(dsn, autocommit=True) as c:
        await c.execute(
            f"CREATE TABLE {table} (id varchar(40) PRIMARY KEY, player_id bigint NOT NULL, day int NOT NULL, "
            "date date NOT NULL, arm_index int NOT NULL, propensity float8 NOT NULL, steps bigint, "
            "created_at timestamptz NOT NULL, rewarded_at timestamptz, UNIQUE (player_id, day))"
        )
    conns = [await psycopg.AsyncConnection.connect(dsn) for _ in range(connections)]
    done = 0

    async def worker(i: int, conn: psycopg.AsyncConnection, until: float) -> None:
        nonlocal done
        day = 0
        while time.perf_counter() < until:
            day += 1
            dec = uuid.uuid4().hex
            async with conn.transaction():
                cur = await conn.execute(
                    f"SELECT day, date, arm_index, steps FROM {table} WHERE player_id = %s ORDER BY day", (i,)
                )
                await cur.fetchall()
                await conn.execute(
                    f"INSERT INTO {table} (id, player_id, day, date, arm_index, propensity, created_at) "
                    "VALUES (%s, %s, %s, current_date, 1, 0.5, now())",
                    (dec, i, day),
                )
            async with conn.transaction():
                await conn.execute(
                    f"UPDATE {table} SET steps = %s, rewarded_at = now() WHERE id = %s AND steps IS NULL",
                    (5000, dec),
                )
            done += 2

    try:
        until = time.perf_counter() + 1.0  # warm-up: prepared statements, caches
        await asyncio.gather(*(worker(i, c, until) for i, c in enumerate(conns)))
        done = 0
        server0, driver0, t0 = _server_cpu(), time.process_time(), time.perf_counter()
        until = t0 + seconds
        await asyncio.gather(*(worker(1000 + i, c, until) for i, c in enumerate(conns)))
        elapsed = time.perf_counter() - t0
        server, driver = _server_cpu() - server0, time.process_time() - driver0
    finally:
        for c in conns:
            await c.close()
        async with await psycopg.AsyncConnection.connect(dsn, autocommit=True) as c:
            await c.execute(f"DROP TABLE {table}")
    return {
        "rps": done / elapsed,
        "server_cpu_ms": 1000 * server / done,
        "driver_cpu_ms": 1000 * driver / done,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.bench.pg_floor", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--dsn", default="host=127.0.0.1 port=5432 user=postgres dbname=test")
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--connections", type=int, default=16)
    p.add_argument("--target", type=float, default=0.25, help="the issue's ratio target")
    args = p.parse_args(argv)
    rows = []
    with UvicornProcess("sim.bench.baseline:app", ready_path=None, uvicorn_args=FAST_UVICORN) as baseline:
        for k in range(args.repeat):
            base = asyncio.run(closed_loop(baseline.port, None, args.connections, args.seconds, 1.0, baseline_work))
            floor = asyncio.run(_floor(args.dsn, args.connections, args.seconds))
            need = args.target * base["rps"]
            cores = need * (floor["server_cpu_ms"] + floor["driver_cpu_ms"]) / 1000
            rows.append((base["rps"], floor, need, cores))
            print(
                f"[#{k}] baseline {base['rps']:.0f} req/s | PostgreSQL round trips alone {floor['rps']:.0f} req/s "
                f"= {100 * floor['rps'] / base['rps']:.1f} % of the baseline | CPU per request: server "
                f"{floor['server_cpu_ms']:.3f} ms, driver {floor['driver_cpu_ms']:.3f} ms | at "
                f"{100 * args.target:.0f} % ({need:.0f} req/s) these two alone need {cores:.2f} cores",
                flush=True,
            )
    med = statistics.median
    print(
        f"medians: baseline {med(r[0] for r in rows):.0f} req/s; floor {med(r[1]['rps'] for r in rows):.0f} req/s "
        f"({100 * med(r[1]['rps'] / r[0] for r in rows):.1f} %); server {med(r[1]['server_cpu_ms'] for r in rows):.3f} "
        f"+ driver {med(r[1]['driver_cpu_ms'] for r in rows):.3f} ms CPU per request; cores needed at the target "
        f"for these two alone: {med(r[3] for r in rows):.2f} of {os.cpu_count()}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
