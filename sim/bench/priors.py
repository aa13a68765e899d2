"""Prior snapshot benchmark: ``python -m sim.bench.priors [--backend sqlite|postgres|both]``.

For each backend and each ``--worker-processes`` value (the server's ``STRIDE_WORKER_PROCESSES``;
default 1), in one run:

1. **Refresh at scale**: an experiment of ``--players`` (100,000) players x ``--days`` (70) rewarded
   decisions, inserted directly in bulk (``populate``: SQLite ``executemany`` in one transaction,
   PostgreSQL ``COPY``), then ``POST /experiments/{id}/priors`` timed ``--repeat`` times (each a
   new manual period, so each computes), on a uvicorn process of the service.
2. **next-arm, pooling on vs off**: two experiments identical but for ``pooling`` (the pooled one
   with a snapshot), the same closed loop of next-arm + reward cycles (``sim.bench.loop``) on
   each, alternated ``--repeat`` times in the same server: requests/s, latency percentiles and
   the server's CPU per cycle, and the ratio pooled / unpooled.
3. **next-arm during a refresh**: the pooled loop while a refresh of the large experiment runs
   (in the server's worker process; with ``--worker-processes 0`` in a worker thread of the API
   process), against the same loop without it.

Prints one JSON document (also written to ``--out``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import json
import os
import secrets
import sqlite3
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy.engine import make_url

from sim.harness.http import Connection
from sim.harness.postgres import DEFAULT_URL, conninfo, temporary_database
from sim.harness.server import ServerProcess

__all__ = ["main", "populate"]

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]


def _rows(experiment_id: int, first_player: int, players: int, days: int, seed: int) -> Iterator[tuple[Any, ...]]:
    """Decision rows (id, player_id, day, date, arm, propensity, forced, version, steps, created,
    rewarded) of ``players`` players with ids from ``first_player``: a level per player, an arm
    effect, noise."""
    rng = np.random.default_rng(seed)
    start = dt.date(2026, 1, 1)
    dates = [(start + dt.timedelta(days=d)).isoformat() for d in range(days)]
    day_numbers = list(range(1, days + 1))
    at = "2026-01-01 00:00:00.000000"
    block = 1000
    for first in range(0, players, block):
        n = min(block, players - first)
        arms = rng.integers(0, 3, size=(n, days))
        level = rng.normal(5000, 900, size=(n, 1))
        steps = np.maximum(0, level + 300 * arms + rng.normal(0, 700, size=(n, days))).astype(np.int64)
        for p, (arm_row, step_row) in enumerate(zip(arms.tolist(), steps.tolist(), strict=True)):
            pid = first_player + first + p
            prefix = f"dec_b{experiment_id}_{pid}_"
            for d, date, a, st in zip(day_numbers, dates, arm_row, step_row, strict=True):
                yield (prefix + str(d), pid, d, date, a, 1 / 3, False, 1, st, at, at)


def populate(url: str, experiment_id: int, players: int, days: int, seed: int = 0) -> None:
    """Insert ``players`` players with ``days`` rewarded decisions each into the experiment, in bulk."""
    backend = make_url(url).get_backend_name()
    at = "2026-01-01 00:00:00.000000"
    if backend == "sqlite":
        conn = sqlite3.connect(make_url(url).database or "", isolation_level=None)
        try:
            conn.execute("BEGIN IMMEDIATE")
            first = int(conn.execute("SELECT coalesce(max(id), 0) + 1 FROM players").fetchone()[0])
            conn.executemany("INSERT INTO players (id, experiment_id, external_id, created_at) VALUES (?, ?, ?, ?)",
                             ((first + p, experiment_id, f"bulk-{first + p}", at) for p in range(players)))
            conn.executemany(
                "INSERT INTO decisions (id, player_id, day, date, arm_index, propensity, forced, config_version, "
                "steps, created_at, rewarded_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                _rows(experiment_id, first, players, days, seed))
            conn.execute("COMMIT")
        finally:
            conn.close()
        return
    import psycopg

    with psycopg.connect(conninfo(url)) as conn:
        first = int(conn.execute("SELECT coalesce(max(id), 0) + 1 FROM players").fetchone()[0])  # type: ignore[index]
        with conn.cursor() as cur:
            with cur.copy("COPY players (id, experiment_id, external_id, created_at) FROM STDIN") as copy:
                for p in range(players):
                    copy.write_row((first + p, experiment_id, f"bulk-{first + p}", at + "+00"))
            with cur.copy("COPY decisions (id, player_id, day, date, arm_index, propensity, forced, config_version, "
                          "steps, created_at, rewarded_at) FROM STDIN") as copy:
                for row in _rows(experiment_id, first, players, days, seed):
                    copy.write_row((*row[:9], row[9] + "+00", row[10] + "+00"))
            cur.execute("SELECT setval(pg_get_serial_sequence('players', 'id'), (SELECT max(id) FROM players))")
            cur.execute("ANALYZE players")
            cur.execute("ANALYZE decisions")
        conn.commit()


def _experiment(client: httpx.Client, name: str, pooled: bool) -> tuple[int, str]:
    body: dict[str, Any] = {"name": name, "arms": ARMS, "strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"},
                            "forced_pulls": 1, "seed": 3, "calendar": "virtual"}
    if pooled:
        body["pooling"] = {"kind": "empirical_bayes"}
    r = client.post("/experiments", json=body)
    r.raise_for_status()
    exp_id = int(r.json()["id"])
    r = client.post(f"/experiments/{exp_id}/keys", json={})
    r.raise_for_status()
    return exp_id, str(r.json()["key"])


def _refresh(client: httpx.Client, exp_id: int) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    r = client.post(f"/experiments/{exp_id}/priors", timeout=600)
    elapsed = time.perf_counter() - t0
    if r.status_code != 201:
        raise RuntimeError(f"refresh answered {r.status_code}: {r.text}")
    return elapsed, r.json()


class _Players:
    """Players of one experiment walked day by day: connection i serves players i, i + C, ..."""

    def __init__(self, players: int, connections: int, tag: str) -> None:
        self.players = [[f"{tag}-{p}" for p in range(i, players, connections)] for i in range(connections)]
        self.next = [(1, 0) for _ in range(connections)]


async def _cycles(port: int, key: str, walk: _Players, seconds: float) -> tuple[list[float], int, float]:
    """Closed loop of next-arm + reward cycles for ``seconds``: next-arm latencies, cycles, time."""
    conns = [await Connection.open(port, key) for _ in walk.players]
    latencies: list[float] = []
    cycles = 0
    start0 = dt.date(2025, 1, 1)

    async def one(i: int, conn: Connection, end: float) -> None:
        nonlocal cycles
        day, k = walk.next[i]
        players = walk.players[i]
        while time.perf_counter() < end:
            pid = players[k]
            date = (start0 + dt.timedelta(days=day - 1)).isoformat()
            t0 = time.perf_counter()
            status, body = await conn.request("POST", f"/players/{pid}/next-arm", f'{{"date":"{date}"}}'.encode())
            latencies.append(time.perf_counter() - t0)
            if status not in (200, 201):
                raise RuntimeError(f"next-arm answered {status}: {body[:200]!r}")
            decision = json.loads(body)
            steps = 4000 + 700 * decision["arm"]["index"] + (sum(map(ord, pid)) * 37 + day * 101) % 1500
            reward = json.dumps({"decision_id": decision["decision_id"], "steps": steps}).encode()
            status, body = await conn.request("POST", f"/players/{pid}/rewards", reward)
            if status not in (200, 201):
                raise RuntimeError(f"reward answered {status}: {body[:200]!r}")
            cycles += 1
            k += 1
            if k == len(players):
                day, k = day + 1, 0
        walk.next[i] = (day, k)

    try:
        t0 = time.perf_counter()
        end = t0 + seconds
        await asyncio.gather(*(one(i, c, end) for i, c in enumerate(conns)))
        return latencies, cycles, time.perf_counter() - t0
    finally:
        for c in conns:
            c.close()


def _loop(server: ServerProcess, key: str, walk: _Players, seconds: float) -> dict[str, Any]:
    cpu0 = server.sample().cpu_s
    latencies, cycles, elapsed = asyncio.run(_cycles(server.port, key, walk, seconds))
    cpu = server.sample().cpu_s - cpu0
    lat = sorted(latencies)

    def pct(q: float) -> float:
        return 1000 * lat[min(len(lat) - 1, int(q * len(lat)))]

    return {"cycles": cycles, "cycles_per_s": cycles / elapsed, "next_arm_p50_ms": pct(0.5),
            "next_arm_p99_ms": pct(0.99), "server_cpu_ms_per_cycle": 1000 * cpu / cycles if cycles else None}


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def run_backend(backend: str, args: argparse.Namespace, worker_processes: int = 1) -> dict[str, Any]:
    with contextlib.ExitStack() as stack:
        url = None if backend == "sqlite" else stack.enter_context(temporary_database(args.postgres_url, "stride_pbench"))
        env = {"STRIDE_PRIOR_REFRESH_POLL_S": "0", "STRIDE_SHED_LAG_MS": "0", "STRIDE_MAX_INFLIGHT": "100000",
               "STRIDE_MAX_QUEUE": "100000", "STRIDE_WORKER_PROCESSES": str(worker_processes)}
        server = stack.enter_context(ServerProcess(url, env=env, uvicorn_args=("--loop", "uvloop", "--http", "httptools")))
        admin = stack.enter_context(httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {server.admin_key}"},
                                                 timeout=60))
        big, _ = _experiment(admin, f"big-{secrets.token_hex(3)}", pooled=True)
        t0 = time.perf_counter()
        populate(server.database_url or "", big, args.players, args.days, seed=1)
        insert_s = time.perf_counter() - t0
        refresh_s, snaps = [], []
        for _ in range(args.repeat):
            s, snap = _refresh(admin, big)
            refresh_s.append(s)
            snaps.append(snap)
        assert all(s["params"] == snaps[0]["params"] for s in snaps)  # the same rows: the same prior
        by_model = {"levels": [round(x, 2) for x in refresh_s]}
        for model in (m for m in args.models if m != "levels"):  # the same rows, a new config version
            r = admin.patch(f"/experiments/{big}", json={"pooling": {"kind": "empirical_bayes", "model": model}})
            r.raise_for_status()
            times = []
            for _ in range(args.repeat):
                t, snap = _refresh(admin, big)
                assert snap["pooled"] and snap["players"] == args.players
                times.append(round(t, 2))
            by_model[model] = times
        if args.refresh_only:
            return {"backend": backend, "worker_processes": worker_processes,
                    "refresh": {"players": args.players, "days": args.days, "insert_s": round(insert_s, 2),
                                "refresh_s_by_model": by_model,
                                "median_s_by_model": {m: _median(v) for m, v in by_model.items()}}}
        if len(by_model) > 1:  # the loops below run with the levels model
            r = admin.patch(f"/experiments/{big}", json={"pooling": {"kind": "empirical_bayes"}})
            r.raise_for_status()

        pooled_id, pooled_key = _experiment(admin, f"on-{secrets.token_hex(3)}", pooled=True)
        plain_id, plain_key = _experiment(admin, f"off-{secrets.token_hex(3)}", pooled=False)
        walk_on = _Players(args.loop_players, args.connections, "on")
        walk_off = _Players(args.loop_players, args.connections, "off")
        # Both with the same earlier players' data (so a prior exists), the loop's players new in
        # both; a warm-up, then the pooled experiment's snapshot.
        for exp_id in (pooled_id, plain_id):
            populate(server.database_url or "", exp_id, args.loop_players * 5, 20, seed=2)
        _loop(server, pooled_key, walk_on, 1.0)
        _loop(server, plain_key, walk_off, 1.0)
        pooled_snap = _refresh(admin, pooled_id)[1]
        on, off = [], []
        for _ in range(args.repeat):
            off.append(_loop(server, plain_key, walk_off, args.seconds))
            on.append(_loop(server, pooled_key, walk_on, args.seconds))
        # next-arm of the pooled experiment while the large experiment refreshes in the same process
        during, quiet = [], []
        window = max(1.0, min(args.seconds, _median(refresh_s) - 1.0))
        for _ in range(args.repeat):
            quiet.append(_loop(server, pooled_key, walk_on, window))
            result: dict[str, Any] = {}

            def background(out: dict[str, Any] = result) -> None:
                out["s"] = _refresh(admin, big)[0]

            th = threading.Thread(target=background)
            th.start()
            time.sleep(0.3)
            during.append(_loop(server, pooled_key, walk_on, window))
            th.join()
            during[-1]["refresh_s"] = result.get("s")

        def summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
            return {key: _median([r[key] for r in runs]) for key in
                    ("cycles_per_s", "next_arm_p50_ms", "next_arm_p99_ms", "server_cpu_ms_per_cycle")}

        s_on, s_off, s_during, s_quiet = summary(on), summary(off), summary(during), summary(quiet)
        return {
            "backend": backend,
            "worker_processes": worker_processes,
            "refresh": {"players": args.players, "days": args.days, "decisions": args.players * args.days,
                        "insert_s": round(insert_s, 2), "refresh_s": [round(s, 2) for s in refresh_s],
                        "median_s": round(_median(refresh_s), 2), "snapshot_players": snaps[0]["players"],
                        "snapshot_observations": snaps[0]["observations"], "pooled": snaps[0]["pooled"]},
            "next_arm": {"pooled": s_on, "unpooled": s_off, "pooled_snapshot_pooled": pooled_snap["pooled"],
                         "ratio_cpu_per_cycle": s_on["server_cpu_ms_per_cycle"] / s_off["server_cpu_ms_per_cycle"],
                         "ratio_cycles_per_s": s_on["cycles_per_s"] / s_off["cycles_per_s"],
                         "ratio_p50": s_on["next_arm_p50_ms"] / s_off["next_arm_p50_ms"]},
            "during_refresh": {"during": s_during, "quiet": s_quiet,
                               "ratio_p50": s_during["next_arm_p50_ms"] / s_quiet["next_arm_p50_ms"],
                               "ratio_p99": s_during["next_arm_p99_ms"] / s_quiet["next_arm_p99_ms"],
                               "refresh_s": [r.get("refresh_s") for r in during]},
        }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.bench.priors", description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["sqlite", "postgres", "both"], default="both")
    parser.add_argument("--players", type=int, default=100_000)
    parser.add_argument("--days", type=int, default=70)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--connections", type=int, default=8)
    parser.add_argument("--loop-players", type=int, default=200)
    parser.add_argument("--postgres-url", default=os.environ.get("STRIDE_TEST_POSTGRES_URL", DEFAULT_URL))
    parser.add_argument("--worker-processes", type=int, nargs="+", default=[1],
                        help="STRIDE_WORKER_PROCESSES of the server, one run per value (0: the refresh "
                        "in a worker thread of the API process)")
    parser.add_argument("--models", nargs="+", default=["levels"], choices=["levels", "arms", "effects"],
                        help="pooling models whose refresh of the same rows is timed (a new config version each)")
    parser.add_argument("--refresh-only", action="store_true", help="time the refreshes, skip the next-arm loops")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    backends = ["sqlite", "postgres"] if args.backend == "both" else [args.backend]
    doc = {"started": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "args": {
        k: v for k, v in vars(args).items() if k not in ("out", "postgres_url")}, "results": [
        run_backend(b, args, w) for b in backends for w in args.worker_processes]}
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
