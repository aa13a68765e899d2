"""Service benchmark: ``python -m sim.bench [--backend sqlite|postgres|both] [--seconds 10] [--repeat 3]``.

In one run it starts, each as its own uvicorn process on loopback:

- the baseline: a bare FastAPI ``async def`` endpoint returning a small pydantic model
  (``sim.bench.baseline:app``);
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
import contextlib
import json
import os
import secrets
import statistics
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sim.bench.bandit_cpu import bandit_cpu
from sim.bench.loop import CycleLoad, baseline_work, closed_loop, setup_experiment
from sim.harness.postgres import DEFAULT_URL, temporary_database
from sim.harness.server import ServerProcess, UvicornProcess, settings_env

__all__ = ["main", "run"]

# The event loop and HTTP parser the service is measured with (uvicorn's choice when installed).
FAST_UVICORN = ("--loop", "uvloop", "--http", "httptools")


@contextlib.contextmanager
def _database(backend: str, postgres_url: str) -> Iterator[str | None]:
    """None for SQLite (the server's own temporary file), else a temporary PostgreSQL database."""
    if backend == "sqlite":
        yield None
        return
    with temporary_database(postgres_url, "stride_bench") as url:
        yield url


def _repeat(args: argparse.Namespace, backend: str, rep: int, base_port: int, port: int, key: str,
            load: CycleLoad, field: tuple[str, CycleLoad] | None = None) -> dict[str, Any]:
    """One baseline window and one service window; prints and returns their figures."""
    baseline = asyncio.run(closed_loop(base_port, None, args.connections, args.seconds, args.warmup, baseline_work))
    with_field: dict[str, Any] | None = None
    if field is not None and rep % 2:  # odd repeats measure the field cycle first (no order bias)
        with_field = asyncio.run(closed_loop(port, field[0], args.connections, args.seconds, args.warmup,
                                             field[1].work))
    service = asyncio.run(closed_loop(port, key, args.connections, args.seconds, args.warmup, load.work))
    extra: dict[str, Any] = {}
    if field is not None:  # the same cycle with the field realities' request fields, in the same run
        if with_field is None:
            with_field = asyncio.run(closed_loop(port, field[0], args.connections, args.seconds, args.warmup,
                                                 field[1].work))
        extra = {"field": with_field, "field_vs_plain_cycles": with_field["cycles_per_s"] / service["cycles_per_s"]}
        print(f"[{backend} #{rep}] with available_arms (undelivered=ignore): {with_field['cycles_per_s']:.0f} cycles/s,"
              f" p99 {with_field['p99_ms']:.1f} ms, errors {with_field['errors']}"
              f" = {extra['field_vs_plain_cycles']:.1%} of the plain cycle", flush=True)
    run_ = {
        "backend": backend,
        "repeat": rep,
        "baseline": baseline,
        "service": service,
        "ratio_rps": service["rps"] / baseline["rps"],
        "ratio_cycles": service["cycles_per_s"] / baseline["rps"],
        "day_reached": load.max_day(),
        **extra,
    }
    print(
        f"[{backend} #{rep}] baseline {baseline['rps']:.0f} req/s (p99 {baseline['p99_ms']:.1f} ms)"
        f" | service {service['rps']:.0f} req/s = {service['cycles_per_s']:.0f} cycles/s,"
        f" p50 {service['p50_ms']:.1f} ms, p99 {service['p99_ms']:.1f} ms,"
        f" errors {service['errors']} | ratio {run_['ratio_rps']:.1%} (requests),"
        f" {run_['ratio_cycles']:.1%} (cycles) | day {run_['day_reached']}",
        flush=True,
    )
    return run_


def _medians(runs: list[dict[str, Any]]) -> dict[str, float]:
    return {
        "baseline_rps": statistics.median(r["baseline"]["rps"] for r in runs),
        "service_rps": statistics.median(r["service"]["rps"] for r in runs),
        "service_cycles_per_s": statistics.median(r["service"]["cycles_per_s"] for r in runs),
        "service_p99_ms": statistics.median(r["service"]["p99_ms"] for r in runs),
        "ratio_rps": statistics.median(r["ratio_rps"] for r in runs),
        "ratio_cycles": statistics.median(r["ratio_cycles"] for r in runs),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    results: dict[str, Any] = {"config": vars(args).copy(), "cpu_count": os.cpu_count(), "runs": []}
    backends = ["sqlite", "postgres"] if args.backend == "both" else [args.backend]
    settings = settings_env(args.setting)
    with UvicornProcess("sim.bench.baseline:app", ready_path=None, uvicorn_args=FAST_UVICORN) as baseline:
        for backend in backends:
            admin_key = "bench-admin-" + secrets.token_hex(8)
            with (
                _database(backend, args.postgres_url) as url,
                ServerProcess(url, admin_key=admin_key, env=settings, workers=args.workers, ready_path=None,
                              uvicorn_args=FAST_UVICORN) as server,
            ):
                client_key = asyncio.run(setup_experiment(server.port, admin_key))
                load = CycleLoad(args.players, args.connections)
                field = None
                if args.field:
                    field_key = asyncio.run(setup_experiment(server.port, admin_key, "bench-field", "ignore"))
                    field = (field_key, CycleLoad(args.players, args.connections, field=True))
                for rep in range(args.repeat):
                    results["runs"].append(_repeat(args, backend, rep, baseline.port, server.port, client_key, load,
                                                   field))
    results["summary"] = {b: _medians([r for r in results["runs"] if r["backend"] == b]) for b in backends}
    if args.field:
        for b in backends:
            runs = [r for r in results["runs"] if r["backend"] == b]
            results["summary"][b]["field_cycles_per_s"] = statistics.median(r["field"]["cycles_per_s"] for r in runs)
            results["summary"][b]["field_vs_plain_cycles"] = statistics.median(r["field_vs_plain_cycles"] for r in runs)
    results["bandit_cpu_at_1000_days"] = bandit_cpu()
    return results


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sim.bench", description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--backend", choices=["sqlite", "postgres", "both"], default="both")
    p.add_argument("--postgres-url", default=os.environ.get("STRIDE_TEST_POSTGRES_URL", DEFAULT_URL))
    p.add_argument("--players", type=int, default=1000)
    p.add_argument("--connections", type=int, default=16)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=2.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--workers", type=int, default=1, help="uvicorn worker processes of the service (baseline: 1)")
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    p.add_argument("--field", action="store_true",
                   help="also measure, in each repeat, the cycle with next-arm's available_arms on an experiment "
                   "with undelivered=ignore (a second experiment on the same server)")
    p.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a service setting, e.g. --setting MAX_QUEUE=0 (STRIDE_MAX_QUEUE); repeatable",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    results = run(args)
    print("\nmedians over repeats:")
    for backend, s in results["summary"].items():
        print(
            f"  {backend}: baseline {s['baseline_rps']:.0f} req/s; service {s['service_rps']:.0f} req/s "
            f"({s['service_cycles_per_s']:.0f} cycles/s), p99 {s['service_p99_ms']:.1f} ms; "
            f"ratio {s['ratio_rps']:.1%} of baseline requests/s ({s['ratio_cycles']:.1%} in cycles)"
        )
        if "field_vs_plain_cycles" in s:
            print(f"  {backend}: with available_arms {s['field_cycles_per_s']:.0f} cycles/s = "
                  f"{s['field_vs_plain_cycles']:.1%} of the plain cycle (median of the per-repeat ratios)")
    print("bandit CPU per decision at 1,000 days of history (fold + decide):")
    for combo, t in results["bandit_cpu_at_1000_days"].items():
        print(f"  {combo}: median {t['median_ms']:.2f} ms, max {t['max_ms']:.2f} ms")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))
    return 0
