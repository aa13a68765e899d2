"""Cost of the study endpoints on large experiments, against a live server (uvicorn on loopback).

For each size N: a SQLite database migrated by Alembic, one experiment with N/70 players x 70 days
of synthetic logged decisions (a floored distribution over 3 arms, the logged arm drawn from it,
10 % of rewards missing) written directly with SQLAlchemy Core, then

* ``POST /experiments/{id}/evaluate`` with one candidate: median wall time of ``--repeats`` runs,
  and the baseline: the core's ``app.bandit.ope.evaluate`` in this process on the same arrays
  (ratio = endpoint / core: the cost of reading and converting the rows);
* during one evaluation, the latency of ``GET /healthz`` on the same server (is the event loop free?),
  against its latency on the idle server;
* ``GET /experiments/{id}/export?format=csv|jsonl`` streamed to /dev/null: wall time, and the
  server process's peak RSS growth over its RSS before the export (sampled every 20 ms).

    python docs/scripts/study_bench.py --sizes 100000 1000000 --repeats 3 --json out.json
    python docs/scripts/study_bench.py --postgres postgresql+psycopg://postgres@127.0.0.1:5432/test ...

``--postgres URL``: the same on a fresh, temporary PostgreSQL database of that server.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import statistics
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine

from app.bandit import BanditConfig, ope
from app.db.models import Decision, Player
from sim.harness.postgres import temporary_database
from sim.harness.procs import process_tree, sample_processes
from sim.harness.server import ServerProcess

DAYS = 70
ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]
LOGGING = {"strategy": {"kind": "egreedy", "epsilon": 0.11}, "oracle": {"kind": "mean"}, "min_propensity": 0.05}
CANDIDATE = {"name": "ucbt", "strategy": {"kind": "ucbt"}, "min_propensity": 0.05}


def synthetic(n_players: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    raw = rng.dirichlet(np.ones(3), size=(n_players, DAYS))
    probs = 0.05 + (1 - 3 * 0.05) * raw
    u = rng.random((n_players, DAYS, 1))
    arms = (u > np.cumsum(probs, axis=2)).sum(axis=2).clip(0, 2)
    steps = rng.poisson(6000 + 800 * arms).astype(float)
    steps[rng.random((n_players, DAYS)) < 0.1] = np.nan
    return {"probs": probs, "arms": arms, "steps": steps}


def fill(server: ServerProcess, experiment_id: int, data: dict[str, np.ndarray],
         contexts: list[list[str | None]] | None = None, prefix: str = "dec") -> None:
    """Players and decisions straight into the database (the decision tables' own columns);
    ``contexts``: each decision's stored context JSON text (player, day), None: none; ``prefix``
    of the decision ids (distinct per experiment filled on one database)."""
    engine = create_engine(server.database_url)
    now = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    n = data["arms"].shape[0]
    start = dt.date(2026, 1, 1)
    with engine.begin() as conn:
        conn.execute(Player.__table__.insert(), [
            {"experiment_id": experiment_id, "external_id": f"p{i}", "created_at": now} for i in range(n)
        ])
        ids = [r[0] for r in conn.exec_driver_sql(
            f"SELECT id FROM players WHERE experiment_id = {experiment_id} ORDER BY id")]
        batch: list[dict[str, Any]] = []
        for i, pid in enumerate(ids):
            for t in range(DAYS):
                arm = int(data["arms"][i, t])
                s = data["steps"][i, t]
                p = data["probs"][i, t].tolist()
                batch.append({
                    "id": f"{prefix}_{i:08d}_{t:03d}", "player_id": pid, "day": t + 1,
                    "date": start + dt.timedelta(days=t), "arm_index": arm, "propensity": p[arm], "forced": False,
                    "config_version": 1, "steps": None if np.isnan(s) else int(s), "created_at": now,
                    "rewarded_at": None if np.isnan(s) else now, "probabilities": p, "reason": "explore",
                    "context": None if contexts is None else contexts[i][t],
                })
            if len(batch) >= 50_000:
                conn.execute(Decision.__table__.insert(), batch)
                batch = []
        if batch:
            conn.execute(Decision.__table__.insert(), batch)
    engine.dispose()


def core_baseline(data: dict[str, np.ndarray]) -> float:
    steps = data["steps"]
    log = ope.LoggedDecisions(
        arms=data["arms"].astype(np.int64), rewards=np.nan_to_num(steps), observed=~np.isnan(steps),
        propensity=np.take_along_axis(data["probs"], data["arms"][..., None], axis=2)[..., 0],
        probabilities=data["probs"],
    )
    target = BanditConfig(arm_values=tuple(a["value"] for a in ARMS), strategy=CANDIDATE["strategy"],
                          min_propensity=CANDIDATE["min_propensity"])
    t0 = time.perf_counter()
    ope.evaluate(log, target)
    return time.perf_counter() - t0


def probe_latency(url: str, stop: threading.Event, out: list[float]) -> None:
    with httpx.Client(timeout=60) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            http.get(url + "/healthz")
            out.append(time.perf_counter() - t0)
            time.sleep(0.02)


def export_rss(server: ServerProcess, admin: dict[str, str], experiment_id: int, fmt: str) -> dict[str, float]:
    assert server.proc is not None
    pids = process_tree(server.proc.pid)
    base = sample_processes(pids).rss_bytes
    peak = [base]
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            peak.append(sample_processes(pids).rss_bytes)
            time.sleep(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    t0 = time.perf_counter()
    size = rows = 0
    with httpx.stream("GET", f"{server.url}/experiments/{experiment_id}/export", params={"format": fmt},
                      headers=admin, timeout=600) as r:
        r.raise_for_status()
        for chunk in r.iter_bytes():
            size += len(chunk)
            rows += chunk.count(b"\n")
    seconds = time.perf_counter() - t0
    stop.set()
    sampler.join()
    return {"seconds": seconds, "rows": rows - (fmt == "csv"), "mb": size / 1e6,
            "rss_before_mb": base / 1e6, "rss_growth_mb": (max(peak) - base) / 1e6}


def run_size(n_decisions: int, repeats: int, postgres: str | None = None) -> dict[str, Any]:
    n_players = n_decisions // DAYS
    data = synthetic(n_players)
    env = {"STRIDE_EVALUATE_MAX_DECISIONS": str(10 * n_decisions)}
    with contextlib.ExitStack() as stack:
        db = stack.enter_context(temporary_database(postgres, "stride_study")) if postgres else None
        server = stack.enter_context(ServerProcess(db, env=env))
        admin = {"Authorization": f"Bearer {server.admin_key}"}
        body = {"name": "bench", "arms": ARMS, **LOGGING}
        exp = httpx.post(f"{server.url}/experiments", json=body, headers=admin).json()
        t0 = time.perf_counter()
        fill(server, exp["id"], data)
        fill_s = time.perf_counter() - t0
        url = f"{server.url}/experiments/{exp['id']}/evaluate"
        times, idle, busy = [], [], []
        with httpx.Client(timeout=60) as http:
            for _ in range(20):
                t = time.perf_counter()
                http.get(server.url + "/healthz")
                idle.append(time.perf_counter() - t)
        for i in range(repeats):
            stop = threading.Event()
            prober = threading.Thread(target=probe_latency, args=(server.url, stop, busy)) if i == 0 else None
            if prober:
                prober.start()
            t = time.perf_counter()
            r = httpx.post(url, json={"candidates": [CANDIDATE]}, headers=admin, timeout=900)
            times.append(time.perf_counter() - t)
            stop.set()
            if prober:
                prober.join()
            r.raise_for_status()
            decisions = r.json()["decisions"]
        core = [core_baseline(data) for _ in range(repeats)]
        exports = {fmt: export_rss(server, admin, exp["id"], fmt) for fmt in ("csv", "jsonl")}
    median, core_median = statistics.median(times), statistics.median(core)
    return {
        "backend": "postgresql" if postgres else "sqlite", "decisions": n_players * DAYS, "evaluated": decisions, "fill_s": fill_s,
        "evaluate_s": times, "evaluate_median_s": median, "core_median_s": core_median,
        "ratio_endpoint_to_core": median / core_median,
        "probe_idle_ms": {"median": 1000 * statistics.median(idle), "max": 1000 * max(idle)},
        "probe_during_evaluate_ms": {"median": 1000 * statistics.median(busy), "max": 1000 * max(busy), "n": len(busy)},
        "export": exports,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--postgres", help="a PostgreSQL server URL (a temporary database is created on it)")
    args = ap.parse_args()
    results = []
    for n in args.sizes:
        res = run_size(n, args.repeats, args.postgres)
        print(json.dumps(res, indent=1), flush=True)
        results.append(res)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
