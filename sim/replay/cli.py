"""The ``replay`` and ``load`` subcommands of ``python -m sim`` (also ``python -m sim.replay``).

``add_replay_commands(subparsers)`` adds both to an argparse subparsers object; each sets
``func`` to a callable taking the parsed namespace and returning the exit status.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as dt
import json
import math
import os
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from sim.experiments import STRATEGIES, TABLE5, cell, paper_cells, simulator
from sim.field import Field
from sim.harness.postgres import DEFAULT_URL

__all__ = ["add_replay_commands", "main", "write_json"]


def _rate(text: str) -> float:
    value = float(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError("a rate is in [0, 1]")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be >= 1")
    return value


def _multiples(text: str) -> tuple[float, ...]:
    values = tuple(float(x) for x in text.split(",") if x.strip())
    if any(v < 0 for v in values):
        raise argparse.ArgumentTypeError("multiples are >= 0")
    return tuple(v for v in values if v > 0)


def _per_arm(text: str) -> tuple[float, ...]:
    return tuple(_rate(x) for x in text.split(","))


def _finite(value: Any) -> Any:
    """JSON has no NaN: write null for a missing statistic (e.g. an SE over one player)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def write_json(path: Path, doc: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_finite(doc), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


def add_replay_commands(subparsers: Any) -> None:
    """The ``replay`` and ``load`` commands of ``python -m sim``."""
    _add_replay(subparsers)
    _add_load(subparsers)


def _add_replay(subparsers: Any) -> None:
    rp = subparsers.add_parser(
        "replay",
        help="replay virtual players through a running (or self-started) Stride server",
        description="Drive N virtual players of a step simulator through the Stride API day by day on a "
        "virtual calendar, compare every decision with the in-process engine, read every history back, "
        "and write DIR/results.json. Without --url a server is started on a free loopback port "
        "(SQLite in a temporary folder) and stopped afterwards. Exits 1 on any difference.",
    )
    rp.add_argument("--url", help="base URL of a running server (default: start one)")
    rp.add_argument("--admin-key", default=os.environ.get("STRIDE_ADMIN_KEY"),
                    help="admin key of the server at --url (default: $STRIDE_ADMIN_KEY)")
    rp.add_argument("--simulator", choices=("stationary", "pattern"), default="pattern")
    rp.add_argument("--reading", choices=("window", "literal"), default="window",
                    help="the pattern simulator's reading (see sim.simulators)")
    rp.add_argument("--strategy", choices=(*STRATEGIES, "thompson", "thompson_reg"), default="egreedy_reg")
    rp.add_argument("--param", type=float,
                    help="the strategy's C, epsilon or Thompson's posterior scale (default: Table 5's value "
                    "for the simulator; Thompson: sim.experiments.THOMPSON_SCALE)")
    rp.add_argument("--forced", action="store_true", help="forced exploration: four pulls per arm (else one)")
    rp.add_argument("--min-propensity", type=_rate, default=0.0, metavar="F",
                    help="every cell's probability floor (0 <= F <= 1/K; default 0: none)")
    rp.add_argument("--pooling", action="store_true",
                    help="learn across players (empirical-Bayes prior): the players of a cell are one cohort, "
                    "a prior snapshot is asked for at each day's end, and the engine comparison runs cohort mode")
    rp.add_argument("--personalized", metavar="STRATEGY:MODEL",
                    help="replay a personalizing cell of `sim pooled` (e.g. kg:arms, greedy:effects) instead of "
                         "--strategy")
    rp.add_argument("--enroll-days", type=_positive, default=1, metavar="D",
                    help="the players enroll over D calendar days (a pooling cell's cohort; 1: all on day 1)")
    rp.add_argument("--heterogeneity", type=float, default=0.0, metavar="H",
                    help="per-player arm shifts U(-H, H) of the simulator (0: the paper's simulators)")
    rp.add_argument("--paper", action="store_true", help="replay all 24 cells of Tables 3 and 4")
    rp.add_argument("--players", type=_positive, default=20, help="virtual players per cell (run ids 0..N-1)")
    rp.add_argument("--seed", type=int, default=0)
    rp.add_argument("--out", type=Path, required=True, help="output folder for results.json")
    rp.add_argument("--concurrency", type=_positive, default=32, help="connections and requests in flight")
    rp.add_argument("--horizon", type=_positive, default=70, help="days per player (the paper: 70)")
    rp.add_argument("--start-date", type=dt.date.fromisoformat, default=dt.date(2026, 1, 1),
                    help="calendar date of study day 1 (YYYY-MM-DD)")
    for name, what in [("skip", "a player skips a day (no next-arm, no reward)"),
                       ("drop", "a day's reward never arrives"),
                       ("late", "a day's reward arrives one day late"),
                       ("retry", "next-arm is asked twice for the same date"),
                       ("duplicate", "a reward is posted twice")]:
        rp.add_argument(f"--{name}-rate", type=_rate, default=0.0, metavar="P", help=f"probability that {what}")
    rp.add_argument("--no-equivalence", action="store_true", help="skip the engine comparison")
    rp.add_argument("--unavailable", type=_per_arm, default=(), metavar="P1,P2,..",
                    help="field mode (sim.field): each arm's probability of being unavailable on a day")
    rp.add_argument("--undelivered-rate", type=_rate, default=0.0, metavar="P",
                    help="field mode: probability that a decision is not delivered (reported so)")
    rp.add_argument("--ignore-undelivered", action="store_true",
                    help="field mode: the experiment's undelivered=ignore (else learn)")
    rp.add_argument("--offline-share", type=_rate, default=0.0, metavar="P",
                    help="field mode: share of days the backend is offline and uses a plan")
    rp.add_argument("--spell-days", type=_positive, default=3, help="field mode: days per offline spell (1..14)")
    rp.add_argument("--workers", type=_positive, default=1, help="uvicorn workers of a self-started server")
    rp.add_argument("--database-url", help="database of a self-started server (default: temporary SQLite)")
    rp.add_argument("--no-progress", action="store_true")
    rp.set_defaults(func=replay_command)


def _add_load(subparsers: Any) -> None:
    lp = subparsers.add_parser(
        "load",
        help="open-loop load test of next-arm + reward cycles (ramp to the ceiling, then sustained)",
        description="Starts servers on loopback (SQLite; PostgreSQL with 1 and 2 workers), ramps an open-loop "
        "schedule of next-arm + reward cycles to find the throughput ceiling, then holds 50%% of it, then "
        "overloads it; reports requests/s, p50/p95/p99 from the intended send times, errors by status and "
        "problem code, shed answers, and the CPU of the server, the generator and the machine, and memory. "
        "See docs/load.md.",
    )
    lp.add_argument("--url", help="load a running server instead (no CPU/memory figures)")
    lp.add_argument("--admin-key", default=os.environ.get("STRIDE_ADMIN_KEY"))
    lp.add_argument("--backends", default="sqlite,postgres:1,postgres:2",
                    help="comma list of sqlite[:workers] / postgres[:workers] (default: %(default)s)")
    lp.add_argument("--postgres-url", default=DEFAULT_URL,
                    help="a PostgreSQL server (a fresh database stride_load_<random> is created and dropped)")
    lp.add_argument("--duration", type=float, default=30.0, help="seconds of the sustained phase")
    lp.add_argument("--step-duration", type=float, default=3.0, help="seconds per ramp step")
    lp.add_argument("--start-rate", type=float, default=50.0, help="first ramp step, cycles/s")
    lp.add_argument("--max-rate", type=float, default=5000.0, help="ramp ceiling, cycles/s")
    lp.add_argument("--ramp-factor", type=float, default=1.5)
    lp.add_argument("--refine", type=int, default=2,
                    help="after the first saturated step, this many steps bisect towards the ceiling")
    lp.add_argument("--keep-up-p99-ms", type=float, default=1000.0,
                    help="a ramp step keeps up only if its cycle p99 is at most this")
    lp.add_argument("--sustain-fraction", type=float, default=0.5, help="sustained rate as a fraction of the ceiling")
    lp.add_argument("--overload", type=_multiples, default=(2.0, 4.0),
                    help="after the sustained phase, one step at each of these multiples of the ceiling "
                    "(comma list; 0: none; default: 2,4)")
    lp.add_argument("--players", type=_positive, default=2000,
                    help="players the cycles rotate over (more are added if all have a cycle in flight)")
    lp.add_argument("--connections", type=_positive, default=1024,
                    help="most keep-alive connections of the generator (split over --generators); opened as needed")
    lp.add_argument("--generators", type=int, default=1,
                    help="load generator processes (0: in the orchestrating process)")
    lp.add_argument("--timeout", type=float, default=10.0, help="client timeout per request, seconds")
    lp.add_argument("--server-max-inflight", type=_positive,
                    help="STRIDE_MAX_INFLIGHT of self-started servers (default: the service's own default)")
    lp.add_argument("--out", type=Path, required=True)
    lp.add_argument("--no-progress", action="store_true")
    lp.set_defaults(func=load_command)


# --- replay -------------------------------------------------------------------------------------


def _cells(args: argparse.Namespace) -> list[Any]:
    if args.paper:
        cells = paper_cells(reading=args.reading)
    elif args.personalized:
        from sim.pooled import personalized_cell

        cells = [personalized_cell(args.personalized, simulator(args.simulator, args.reading))]
    else:
        cells = [cell(args.strategy, simulator(args.simulator, args.reading), args.forced, param=args.param)]
    if args.horizon != 70:
        cells = [dataclasses.replace(c, simulator=dataclasses.replace(c.simulator, horizon=args.horizon)) for c in cells]
    if args.min_propensity:
        cells = [dataclasses.replace(c, config=type(c.config).model_validate(
            {**c.config.model_dump(), "min_propensity": args.min_propensity})) for c in cells]
    if args.pooling:
        cells = [dataclasses.replace(c, config=type(c.config).model_validate(
            {**c.config.model_dump(), "pooling": {"kind": "empirical_bayes"}})) for c in cells]
    if args.heterogeneity:
        cells = [dataclasses.replace(c, simulator=dataclasses.replace(c.simulator, heterogeneity=args.heterogeneity))
                 for c in cells]
    if args.unavailable or args.undelivered_rate or args.offline_share:
        field = Field(unavailable=args.unavailable, undelivered=args.undelivered_rate,
                      ignore_undelivered=args.ignore_undelivered, offline_share=args.offline_share,
                      spell_days=args.spell_days)
        if field.unavailable and any(len(field.unavailable) != c.config.n_arms for c in cells):
            raise ValueError("--unavailable needs one probability per arm")
        cells = [dataclasses.replace(c, field=field) for c in cells]
    return cells


def replay_command(args: argparse.Namespace) -> int:
    from sim.harness.server import ServerProcess
    from sim.replay.client import ApiError, StrideClient
    from sim.replay.faults import Faults
    from sim.replay.run import run_replay

    faults = Faults(skip=args.skip_rate, drop=args.drop_rate, late=args.late_rate, retry=args.retry_rate,
                    duplicate=args.duplicate_rate)
    try:
        cells = _cells(args)
    except ValueError as exc:  # e.g. a floor above 1/K (pydantic's ValidationError is a ValueError)
        print(f"replay: invalid cell configuration: {exc}", file=sys.stderr)
        return 2
    if args.enroll_days > 1 and any(c.config.pooling is None for c in cells):
        print("replay: --enroll-days needs a pooling cell (--pooling or --personalized)", file=sys.stderr)
        return 2
    with ExitStack() as stack:
        if args.url:
            if not args.admin_key:
                print("replay: --url needs --admin-key (or STRIDE_ADMIN_KEY)", file=sys.stderr)
                return 2
            url, key, server_info = args.url, args.admin_key, {"url": args.url, "self_started": False}
        else:
            server = stack.enter_context(ServerProcess(args.database_url, workers=args.workers))
            url, key = server.url, server.admin_key
            server_info = {"url": url, "self_started": True, "backend": server.backend, "workers": args.workers}
            print(f"replay: started a server at {url} ({server.backend}, {args.workers} worker(s))", file=sys.stderr)

        async def go() -> dict[str, Any]:
            async with StrideClient(url, key=key, concurrency=args.concurrency) as client:
                return await run_replay(client, cells, n_players=args.players, seed=args.seed, faults=faults,
                                        start=args.start_date, progress=False if args.no_progress else None,
                                        equivalence=not args.no_equivalence, enroll_days=args.enroll_days)

        try:
            doc = asyncio.run(go())
        except ApiError as exc:
            print(f"REPLAY FAILED: the server answered unexpectedly: {exc}", file=sys.stderr)
            return 1
    doc["server"] = server_info
    doc["table5"] = TABLE5
    out = args.out / "results.json"
    write_json(out, doc)
    eq = doc["equivalence"]
    print(f"replay: {len(doc['cells'])} cell(s) x {args.players} players, {doc['requests']} requests in "
          f"{doc['elapsed_s']} s ({doc['throughput_rps']} req/s), latency ms {doc['latency_ms']}", file=sys.stderr)
    if eq is not None:
        print(f"replay: equivalence with the engine: {eq['decisions']} decisions, {eq['mismatches']} differing arms, "
              f"{eq['probability_mismatches']} differing distributions, {eq['reason_mismatches']} differing reasons",
              file=sys.stderr)
    print(f"replay: core recomputation: {doc['core_check']}; wrote {out}", file=sys.stderr)
    if doc["failures"]:
        print(f"REPLAY FAILED: {len(doc['failures'])} problem(s):", file=sys.stderr)
        for f in doc["failures"][:30]:
            print("  " + f, file=sys.stderr)
        return 1
    return 0


# --- load ---------------------------------------------------------------------------------------


def load_command(args: argparse.Namespace) -> int:
    import signal

    from sim.load import LoadOptions, run_load_suite

    # SIGTERM like Ctrl-C: the servers, temporary databases and generator processes are cleaned up.
    signal.signal(signal.SIGTERM, signal.default_int_handler)

    options = LoadOptions(
        duration=args.duration, step_duration=args.step_duration, start_rate=args.start_rate,
        max_rate=args.max_rate, ramp_factor=args.ramp_factor, refine=args.refine,
        keep_up_p99_ms=args.keep_up_p99_ms, sustain_fraction=args.sustain_fraction, overload=args.overload,
        players=args.players, connections=args.connections, generators=args.generators, timeout=args.timeout,
        progress=not args.no_progress,
    )
    doc = run_load_suite(options, backends=args.backends.split(","), url=args.url, admin_key=args.admin_key,
                         postgres_url=args.postgres_url,
                         server_env={"STRIDE_MAX_INFLIGHT": str(args.server_max_inflight)}
                         if args.server_max_inflight else None)
    out = args.out / "load.json"
    write_json(out, doc)
    for run in doc["runs"]:
        print(f"load: {run['backend']}: {_load_line(run)}", file=sys.stderr)
    print(f"load: wrote {out}", file=sys.stderr)
    return 1 if doc.get("failures") else 0


def _load_line(run: dict[str, Any]) -> str:
    """One line per backend: ceiling, sustained latency, errors, resources, overload answers."""
    s = run.get("summary")
    if s is None:
        return str(run.get("error"))
    lat = s["sustained_latency_ms"]
    step = s.get("ceiling_step") or {}
    parts = [
        f"ceiling {s['ceiling_cycles_per_s']} cycles/s (server CPU {step.get('server_cpu_percent')}%, "
        f"generator CPU {step.get('generator_cpu_percent')}%)",
        f"sustained {s['sustained_cycles_per_s']} cycles/s: p50/p95/p99 ms next-arm "
        f"{lat['next_arm']['p50']}/{lat['next_arm']['p95']}/{lat['next_arm']['p99']}, reward "
        f"{lat['reward']['p50']}/{lat['reward']['p95']}/{lat['reward']['p99']}, cycle "
        f"{lat['cycle']['p50']}/{lat['cycle']['p95']}/{lat['cycle']['p99']}",
        f"errors {s['sustained_errors']} {s.get('sustained_problems') or ''}".rstrip(),
        f"server CPU {s['server'].get('cpu_percent')}%, RSS {s['server'].get('rss_mb_first')} -> "
        f"{s['server'].get('rss_mb_last')} MB ({s['server'].get('rss_mb_per_min')} MB/min)" if s.get("server") else "",
    ]
    for v in s.get("overload", []):
        parts.append(f"overload x{v['multiple']:g}: 2xx {v['answered_2xx']}, 503 {v['shed_503']}, 429 {v['shed_429']} "
                     f"(p99 {v['shed_latency_ms']['p99']} ms), timeouts {v['timeouts']}, "
                     f"queue timeouts {v['client_queue_timeouts']}, other {v['other_errors']}")
    parts.append(f"targets {s['targets']}")
    return "; ".join(p for p in parts if p)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.replay")
    add_replay_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))
