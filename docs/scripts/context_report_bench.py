"""Cost of the report's context section (GET /experiments/{id}/report) on a large experiment,
against a live server (uvicorn on loopback).

Two experiments of N/70 players x 70 days of synthetic decisions (``study_bench.synthetic`` /
``fill``) on one server: one with three context features (``weekend`` binary, ``temp`` numeric in
[-20, 45] stored with ``--temp-decimals`` decimals (1: about 3,900 distinct stored texts; 3:
nearly one per decision, the worst case for the one pass over the groups), ``weather``
categorical; 5 % of decisions without context, 10 % without temp), and the baseline: the same
decisions in an experiment without features (the report without its context section). Median
wall time of ``--repeats`` reports of each, interleaved, after one warm-up each. Then, on the
experiment with features, ``POST /experiments/{id}/evaluate`` with a contextual candidate (the
experiment's oracle, epsilon-greedy) against the same candidate without features (its baseline:
the cost of reading the stored contexts and folding them), median of ``--repeats`` each,
interleaved, after one warm-up.

    python docs/scripts/context_report_bench.py --decisions 100000 --repeats 5 [--temp-decimals 3]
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


def contexts(n_players: int, decimals: int = 1, seed: int = 1) -> list[list[str | None]]:
    rng = np.random.default_rng(seed)
    start = rng.integers(0, 7, n_players)
    temp = np.round(rng.uniform(-20, 45, (n_players, DAYS)), decimals)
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


def run(n_decisions: int, repeats: int, postgres: str | None, decimals: int = 1) -> dict[str, Any]:
    n_players = n_decisions // DAYS
    data = synthetic(n_players)
    stored = contexts(n_players, decimals)
    with contextlib.ExitStack() as stack:
        db = stack.enter_context(temporary_database(postgres, "stride_ctx")) if postgres else None
        server = stack.enter_context(ServerProcess(db))
        admin = {"Authorization": f"Bearer {server.admin_key}"}
        ids = {}
        for name, extra in (("context", {"oracle": ORACLE}), ("plain", {})):
            body = {"name": f"bench-{name}", "arms": ARMS, **LOGGING, **extra}
            ids[name] = httpx.post(f"{server.url}/experiments", json=body, headers=admin).json()["id"]
            fill(server, ids[name], data, stored if name == "context" else None, prefix=name)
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
            plain_oracle = {k: v for k, v in ORACLE.items() if k not in ("context", "arm_effects")}
            candidates = {"contextual": {"name": "ctx", "strategy": {"kind": "egreedy", "epsilon": 0.1},
                                         "oracle": ORACLE, "min_propensity": 0.05},
                          "plain": {"name": "plain", "strategy": {"kind": "egreedy", "epsilon": 0.1},
                                    "oracle": plain_oracle, "min_propensity": 0.05}}
            url = f"{server.url}/experiments/{ids['context']}/evaluate"
            evaluate: dict[str, list[float]] = {k: [] for k in candidates}
            for c in candidates.values():
                http.post(url, json={"candidates": [c]}, headers=admin).raise_for_status()
            for _ in range(repeats):
                for name, c in candidates.items():
                    t0 = time.perf_counter()
                    http.post(url, json={"candidates": [c]}, headers=admin).raise_for_status()
                    evaluate[name].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    ev = {k: statistics.median(v) for k, v in evaluate.items()}
    return {"backend": "postgresql" if postgres else "sqlite", "decisions": n_players * DAYS,
            "distinct_contexts": len({c for row in stored for c in row}), "temp_decimals": decimals,
            "report_s": times, "median_s": med, "ratio_context_to_plain": med["context"] / med["plain"],
            "evaluate_s": evaluate, "evaluate_median_s": ev, "evaluate_ratio": ev["contextual"] / ev["plain"],
            "levels": {f["name"]: [lv["decisions"] for lv in f["levels"]] for f in report["context"]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--temp-decimals", type=int, default=1)
    ap.add_argument("--postgres", help="a PostgreSQL server URL (a temporary database is created on it)")
    args = ap.parse_args()
    print(json.dumps(run(args.decisions, args.repeats, args.postgres, args.temp_decimals), indent=1))


if __name__ == "__main__":
    main()
