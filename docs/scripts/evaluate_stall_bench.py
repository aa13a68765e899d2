"""Stall of decisions while POST /experiments/{id}/evaluate runs: in a worker process against in
the API process, on live servers (uvicorn on loopback, SQLite).

For each ``STRIDE_EVALUATE_WORKERS`` value (default: 0 = the API process's worker threads, the
baseline, and 1 = a worker process): a server on a fresh SQLite database, one experiment of N
synthetic logged decisions (``study_bench.synthetic`` / ``fill``: N/70 players x 70 days, a
floored distribution over 3 arms, 10 % of rewards missing), a second experiment with a client key,
one warm-up evaluation (it starts the worker), then ``--repeats`` times: one evaluation (the
``study_bench`` UCBT candidate) while a client sends ``POST /players/{id}/next-arm`` for new
players of the second experiment back to back; the latency of every decision that started while
the evaluation ran is recorded. Idle: the same decisions without an evaluation.

    python docs/scripts/evaluate_stall_bench.py --decisions 100000 --repeats 5 --json out.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from study_bench import ARMS, CANDIDATE, LOGGING, fill, synthetic

from sim.harness.server import ServerProcess

DAYS = 70


def _decisions(http: httpx.Client, prefix: str, stop: threading.Event | None, count: int) -> tuple[list[float], int]:
    """Back-to-back decisions for new players: their latencies, and how many were shed (503:
    the server's event-loop lag guard, STRIDE_SHED_LAG_MS)."""
    out: list[float] = []
    shed = i = 0
    while (stop is None and i < count) or (stop is not None and not stop.is_set()):
        t0 = time.perf_counter()
        r = http.post(f"/players/{prefix}{i}/next-arm")
        out.append(time.perf_counter() - t0)
        if r.status_code == 503:
            shed += 1
        else:
            r.raise_for_status()
        i += 1
    return out, shed


def _collect(out: dict[str, Any], http: httpx.Client, prefix: str, stop: threading.Event) -> None:
    out["latency"], out["shed"] = _decisions(http, prefix, stop, 0)


def _summary(lat: list[float], shed: int) -> dict[str, float]:
    s = sorted(lat)
    return {"n": len(s), "shed_503": shed, "median_ms": 1000 * statistics.median(s),
            "p99_ms": 1000 * s[int(0.99 * (len(s) - 1))], "max_ms": 1000 * s[-1]}


def run(workers: int, n_decisions: int, repeats: int) -> dict[str, Any]:
    data = synthetic(n_decisions // DAYS)
    env = {"STRIDE_EVALUATE_MAX_DECISIONS": str(10 * n_decisions), "STRIDE_EVALUATE_WORKERS": str(workers)}
    with ServerProcess(env=env) as server:
        admin = {"Authorization": f"Bearer {server.admin_key}"}
        exp = httpx.post(f"{server.url}/experiments", json={"name": "logged", "arms": ARMS, **LOGGING}, headers=admin).json()
        fill(server, exp["id"], data)
        live = httpx.post(f"{server.url}/experiments", json={"name": "live", "arms": ARMS, **LOGGING}, headers=admin).json()
        key = httpx.post(f"{server.url}/experiments/{live['id']}/keys", headers=admin).json()["key"]
        url = f"{server.url}/experiments/{exp['id']}/evaluate"
        body = {"candidates": [CANDIDATE]}
        t0 = time.perf_counter()
        httpx.post(url, json=body, headers=admin, timeout=900).raise_for_status()
        warmup = time.perf_counter() - t0
        runs = []
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {key}"}, timeout=60) as http:
            idle = _summary(*_decisions(http, "idle", None, 200))
            for r in range(repeats):
                stop = threading.Event()
                got: dict[str, Any] = {}
                prober = threading.Thread(target=_collect, args=(got, http, f"busy{r}_", stop))
                prober.start()
                t0 = time.perf_counter()
                resp = httpx.post(url, json=body, headers=admin, timeout=900)
                seconds = time.perf_counter() - t0
                stop.set()
                prober.join()
                resp.raise_for_status()
                runs.append({"evaluate_s": seconds, **_summary(got["latency"], got["shed"])})
    return {
        "workers": workers, "decisions": (n_decisions // DAYS) * DAYS, "warmup_evaluate_s": warmup, "idle": idle,
        "runs": runs,
        "median_of_runs": {k: statistics.median(x[k] for x in runs)
                           for k in ("evaluate_s", "n", "shed_503", "median_ms", "p99_ms", "max_ms")},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--decisions", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    results = [run(w, args.decisions, args.repeats) for w in args.workers]
    for res in results:
        print(json.dumps(res, indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
