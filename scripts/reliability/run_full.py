"""The full-size reliability runs (docs/reliability.md), with their figures.

    bash scripts/reliability/run_full.sh [--only crash,outage,...] [--out results.json]

Items: fuzz (1), model (2), concurrency (3), crash (4, SQLite SIGKILL), outage (4, PostgreSQL
immediate stop), durability (5, NORMAL vs FULL cost), pytest (6-8: isolation, limits, migrations
with the bounded sizes, which are already exhaustive for these), determinism (9). Needs the shared
PostgreSQL (STRIDE_TEST_POSTGRES_URL) for the PostgreSQL halves, and root for the private cluster.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from sim.harness.api import START_DATE, LiveServer, create_experiment, egreedy_experiment  # noqa: E402
from sim.harness.backends import postgres_backend, sqlite_backend  # noqa: E402
from sim.harness.crash import run_pg_outage, run_sqlite_crash, seeded_sequences  # noqa: E402
from sim.harness.fault_replay import Replay  # noqa: E402
from sim.harness.fuzz import run_schemathesis  # noqa: E402
from sim.harness.postgres import unavailable  # noqa: E402

ALL = ("fuzz", "model", "concurrency", "crash", "outage", "durability", "pytest", "determinism")


def _backends(tmp: Path, tag: str) -> list[Any]:
    out = [sqlite_backend(Path(tempfile.mkdtemp(prefix=f"{tag}_", dir=tmp)))]
    if unavailable() is None:
        out.append(postgres_backend(f"rel_full_{tag}"))
    return out


def fuzz(tmp: Path) -> dict[str, Any]:
    res: dict[str, Any] = {}
    for b in _backends(tmp, "fuzz"):
        try:
            r = run_schemathesis(b.url, tmp, max_examples=200)
            res[b.name] = {s: {k: v for k, v in r[s].items() if k != "report_tail" or (v and r[s]["exit_code"])}
                           for s in ("client", "admin")}
            res[b.name]["server_log_5xx"] = r["server_log_5xx"]
            # Every check schemathesis has (informational: findings beyond the strict checks).
            r_all = run_schemathesis(b.url, tmp, max_examples=50, checks="all")
            res[b.name]["all_checks_informational"] = {
                s: {"unique_failures": r_all[s]["unique_failures"], "test_cases": r_all[s]["test_cases"],
                    "report_tail": r_all[s]["report_tail"][-3000:]} for s in ("client", "admin")}
        finally:
            b.close()
    return res


def _pytest(paths: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *paths],
                          cwd=str(ROOT), env=dict(os.environ, **(env or {})), capture_output=True, text=True)
    last = [ln for ln in proc.stdout.splitlines() if ln.strip()][-1:] or [""]
    return {"exit_code": proc.returncode, "summary": last[0], "seconds": round(time.perf_counter() - t0, 1),
            "tail": proc.stdout[-3000:] if proc.returncode else ""}


def model(tmp: Path) -> dict[str, Any]:
    return _pytest(["tests/reliability/test_state_machine.py"], {"STRIDE_RELIABILITY_FULL": "1"})


def concurrency(tmp: Path) -> dict[str, Any]:
    return _pytest(["tests/concurrency/test_async_bursts.py"], {"STRIDE_RELIABILITY_ROUNDS": "40"})


def crash(tmp: Path) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="crash_", dir=tmp))
    r = run_sqlite_crash(work, players=100, days=50, kills=25, seed=101)
    # No arm changed by a retry, checked against a fault-free replay of the same seed.
    ref_work = Path(tempfile.mkdtemp(prefix="crashref_", dir=tmp))
    ref_db = sqlite_backend(ref_work)
    try:
        with LiveServer(ref_db.url, ref_work / "server.log") as server:
            import httpx

            with httpx.Client(base_url=server.base_url, timeout=30) as c:
                _, key, _ = create_experiment(c, egreedy_experiment("crash-101", seed=101))
            ref = Replay(server.base_url, key, players=100, days=50, seed=101, workers=8)
            asyncio.run(ref.run())
        seq = r.pop("sequence")
        r["arms_equal_fault_free_replay"] = [x[:4] for x in seq] == [x[:4] for x in ref.sequence()]
    finally:
        ref_db.close()
    return r


def outage(tmp: Path) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="outage_", dir=tmp))
    return run_pg_outage(workdir=work, players=40, days=40, outages=3, outage_s=5.0, seed=102)


def durability(tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for mode in ("NORMAL", "FULL"):
        work = Path(tempfile.mkdtemp(prefix=f"dur_{mode}_", dir=tmp))
        b = sqlite_backend(work)
        with LiveServer(b.url, work / "server.log", env={"STRIDE_SQLITE_SYNCHRONOUS": mode}) as server:
            import httpx

            with httpx.Client(base_url=server.base_url, timeout=30) as c:
                _, key, _ = create_experiment(c, egreedy_experiment(f"dur-{mode}"))
            lat: list[float] = []
            with httpx.Client(base_url=server.base_url, timeout=30) as c:  # one writer: per-commit latency
                for d in range(300):
                    t0 = time.perf_counter()
                    r = c.post(f"/players/d{d % 10}/next-arm", json={"date": (START_DATE + dt.timedelta(days=d // 10)).isoformat()},
                               headers={"Authorization": f"Bearer {key}"})
                    lat.append(time.perf_counter() - t0)
                    assert r.status_code in (200, 201), r.text
            replay = Replay(server.base_url, key, players=40, days=25, seed=5, workers=8, prefix="q")
            stats = asyncio.run(replay.run())
        lat.sort()
        out[mode] = {"serial_write_p50_ms": round(lat[len(lat) // 2] * 1000, 2),
                     "serial_write_p99_ms": round(lat[int(len(lat) * 0.99)] * 1000, 2),
                     "replay_requests": stats.attempts, "replay_elapsed_s": round(stats.elapsed_s, 2),
                     "replay_rps": round(stats.attempts / stats.elapsed_s, 1)}
    return out


def pytest_items(tmp: Path) -> dict[str, Any]:
    return _pytest(["tests/reliability/test_isolation.py", "tests/limits/test_live_limits.py",
                    "tests/migrations/test_live_migrations.py", "tests/reliability/test_durability.py"])


def determinism(tmp: Path) -> dict[str, Any]:
    runs: dict[str, Any] = {}
    for label in ("a", "b"):
        for b in _backends(tmp, f"det{label}"):
            try:
                runs[f"{b.name}-{label}"] = seeded_sequences(
                    b.url, tmp, players=50, days=30, seed=9, strategies=("egreedy", "edecr", "ucb1", "ucbt"), tag=label)
            finally:
                b.close()
    ref_label = next(iter(runs))
    ref = runs[ref_label]
    return {"runs": sorted(runs), "decisions_per_run": sum(len(v) for v in ref.values()),
            "identical": {k: v == ref for k, v in runs.items()}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=",".join(ALL))
    ap.add_argument("--out", default=str(ROOT / "reliability-full.json"))
    args = ap.parse_args()
    funcs = {"fuzz": fuzz, "model": model, "concurrency": concurrency, "crash": crash, "outage": outage,
             "durability": durability, "pytest": pytest_items, "determinism": determinism}
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="stride_rel_full_") as tmpdir:
        for name in args.only.split(","):
            t0 = time.perf_counter()
            print(f"== {name}", flush=True)
            try:
                results[name] = funcs[name](Path(tmpdir))
            except Exception as exc:  # report and go on with the other items
                results[name] = {"error": repr(exc)}
            results[name]["_seconds"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(results[name], indent=1, default=str)[:6000], flush=True)
            Path(args.out).write_text(json.dumps(results, indent=1, default=str))
    print(f"results in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
