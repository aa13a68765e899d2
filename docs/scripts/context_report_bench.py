"""Cost of the report's context section (GET /experiments/{id}/report) on a large experiment,
against a live server (uvicorn on loopback).

Two experiments of N/70 players x 70 days of synthetic decisions (``study_bench.synthetic`` /
``fill``) on one server: one with three context features (``weekend`` binary, ``temp`` numeric in
[-20, 45] stored with one decimal, so that most stored texts are distinct, ``weather``
categorical; 5 % of decisions without context, 10 % without temp), and the baseline: the same
decisions in an experiment without features (the report without its context section). Median
wall time of ``--repeats`` reports of each, interleaved, after one warm-up each.

    python docs/scripts/context_report_bench.py --decisions 100000 --repeats 5
    python docs/scripts/context_report_bench.py --postgres postgresql+psycopg://postgres@127.0.0.1:5432/test ...
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import time
from typing import Any

import httpx
import numpy as np
from study_bench import ARMS, DAYS, LOGGING, fill, synthetic

from sim.harness.postgres import temporary_database
from sim.harness.server import ServerProcess

FEATURES = [
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "temp", "kind": "numeric", "low": -20, "high": 45},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
]
ORACLE = {"kind": "regression", "lags": 1, "ridge": 0.01, "context": FEATURES, "arm_effects": "indicator"}


def contexts(n_players: int, seed: int = 1) -> list[list[str | None]]:
    rng = np.random.default_rng(seed)
    start = rng.integers(0, 7, n_players)
    temp = np.round(rng.uniform(-20, 45, (n_players, DAYS)), 1)
    weather = rng.integers(0, 3, (n_players, DAYS))
    none, no_temp = rng.random((n_players, DAYS)) < 0.05, rng.random((n_players, DAYS)) < 0.1
    out: list[list[str | None]] = []
    for i in range(n_players):
        row: list[str | None] = []
        for t in range(DAYS):
            if none[i, t]:
                row.append(None)
                continue
            values: dict[str, Any] = {"weekend": bool((start[i] + t) % 7 >= 5),
                                      "weather": ["sun", "rain", "snow"][weather[i, t]]}
            if not no_temp[i, t]:
                values["temp"] = float(temp[i, t])
            row.append(json.dumps(values, sort_keys=True))
        out.append(row)
    return out


def run(n_decisions: int, repeats: int, postgres: str | None) -> dict[str, Any]:
    n_players = n_decisions // DAYS
    data = synthetic(n_players)
    with contextlib.ExitStack() as stack:
        db = stack.enter_context(temporary_database(postgres, "stride_ctx")) if postgres else None
        server = stack.enter_context(ServerProcess(db))
        admin = {"Authorization": f"Bearer {server.admin_key}"}
        ids = {}
        for name, extra in (("context", {"oracle": ORACLE}), ("plain", {})):
            body = {"name": f"bench-{name}", "arms": ARMS, **LOGGING, **extra}
            ids[name] = httpx.post(f"{server.url}/experiments", json=body, headers=admin).json()["id"]
            fill(server, ids[name], data, contexts(n_players) if name == "context" else None, prefix=name)
        times: dict[str, list[float]] = {"context": [], "plain": []}
        with httpx.Client(timeout=600) as http:
            for name in ids:
                http.get(f"{server.url}/experiments/{ids[name]}/report", headers=admin).raise_for_status()
            for _ in range(repeats):
                for name in ids:
                    t0 = time.perf_counter()
                    r = http.get(f"{server.url}/experiments/{ids[name]}/report", headers=admin)
                    times[name].append(time.perf_counter() - t0)
                    r.raise_for_status()
            report = http.get(f"{server.url}/experiments/{ids['context']}/report", headers=admin).json()
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"backend": "postgresql" if postgres else "sqlite", "decisions": n_players * DAYS,
            "report_s": times, "median_s": med, "ratio_context_to_plain": med["context"] / med["plain"],
            "levels": {f["name"]: [lv["decisions"] for lv in f["levels"]] for f in report["context"]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--postgres", help="a PostgreSQL server URL (a temporary database is created on it)")
    args = ap.parse_args()
    print(json.dumps(run(args.decisions, args.repeats, args.postgres), indent=1))


if __name__ == "__main__":
    main()
