"""``python -m sim``: reproduce the paper's tables and figures, Table 1, the tuning sweep, benchmarks."""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.bandit import PoolingConfig, RegressionOracleConfig
from sim.analysis import backward_elimination, burn_in_profile
from sim.cluster import ClusterError, add_scheduler_option
from sim.context_cells import add_context_command
from sim.engine import DEFAULT_CHUNK, CellResult, run
from sim.experiments import (
    SIMULATORS,
    STRATEGIES,
    TABLE5,
    THOMPSON_SCALE,
    cell,
    fig5_cells,
    paper_cells,
    simulator,
)
from sim.ope import add_ope_command
from sim.paper import TABLE1
from sim.replay.cli import add_replay_commands
from sim.simulators import BLOCK, Simulator

DEFAULT_WORKERS = min(2, os.cpu_count() or 1)
TUNE_GRID = {
    "ucb1": (400.0, 800.0, 1200.0, 1600.0, 2000.0, 2500.0, 3000.0, 4000.0, 6000.0, 10000.0),
    "egreedy": (0.01, 0.02, 0.03, 0.05, 0.07, 0.09, 0.11, 0.13, 0.15, 0.2),
    "edecr": (0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.5),
    "thompson": (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0),
}
TUNE_GRID["thompson_reg"] = TUNE_GRID["thompson"]


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(",") if x)


def _engine_args(p: argparse.ArgumentParser, runs: int) -> None:
    p.add_argument("--runs", type=int, default=runs)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS)
    add_scheduler_option(p)
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, help=f"runs per chunk, a multiple of {BLOCK}")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--continuous", action="store_true", help="real-valued rewards instead of integer steps")
    p.add_argument("--simulator-reading", choices=("window", "literal"), default="window",
                   help="pattern simulator: runs are windows of a stationary stream (default) or the "
                        "literal reading (days 1-7 Gamma, AR from day 8)")


def _regression_args(p: argparse.ArgumentParser) -> None:
    d = RegressionOracleConfig.model_validate({})
    g = p.add_argument_group("regression oracle (the paper's open choices; defaults: the reading used)")
    g.add_argument("--reg-intercept", action=argparse.BooleanOptionalAction, default=d.intercept)
    g.add_argument("--reg-padding", choices=("zero", "skip"), default=d.padding)
    g.add_argument("--reg-underdetermined", choices=("mean", "min_norm"), default=d.underdetermined)
    g.add_argument("--reg-ridge", type=float, default=d.ridge)


def _regression(a: argparse.Namespace) -> RegressionOracleConfig:
    return RegressionOracleConfig.model_validate({
        "intercept": a.reg_intercept, "padding": a.reg_padding,
        "underdetermined": a.reg_underdetermined, "ridge": a.reg_ridge})


def _run(cells: Sequence[Any], a: argparse.Namespace, **kw: Any) -> list[CellResult]:
    return run(cells, a.seed, a.runs, workers=a.workers, chunk=a.chunk, scheduler=a.scheduler,
               progress=False if a.no_progress else None, **kw)


def _peak_rss_mb() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024


def cmd_reproduce(a: argparse.Namespace) -> int:
    from sim.plots import write_figures
    from sim.report import write_report, write_results

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = paper_cells(a.simulator_reading, not a.continuous, _regression(a))
    extra = fig5_cells(not a.continuous)
    t0 = time.perf_counter()
    results = _run(cells + extra, a)
    elapsed = time.perf_counter() - t0
    main, fig5 = results[: len(cells)], results[len(cells) :]
    write_results(out / "results.json", main, a.runs, a.seed)
    (out / "daily.json").write_text(json.dumps(
        {"runs": a.runs, "seed": a.seed, "cells": [
            {"simulator": r.cell.simulator.name, "forced": r.cell.config.forced_pulls > 1, "name": r.cell.name,
             "daily": r.daily.tolist()} for r in results]}) + "\n")
    figures = [] if a.no_figures else write_figures(out, main, fig5, a.seed, a.simulator_reading)
    reg = _regression(a)
    settings = {
        "pattern reading": a.simulator_reading, "rewards": "continuous" if a.continuous else "integer steps",
        "regression oracle": f"intercept={reg.intercept}, padding={reg.padding}, "
                             f"underdetermined={reg.underdetermined}, ridge={reg.ridge:g}",
        "workers": f"Dask cluster at {a.scheduler}" if a.scheduler else a.workers, "chunk": a.chunk,
        "engine time": f"{elapsed:.1f} s for {len(results)} cells ({a.runs * 70 * len(results) / elapsed / 1e6:.1f} M decisions/s)",
    }
    write_report(out / "report.md", main, fig5, a.runs, a.seed, settings, figures)
    print(f"{len(results)} cells x {a.runs:,} runs in {elapsed:.1f} s; peak RSS {_peak_rss_mb():.0f} MB; "
          f"wrote {out}/results.json, report.md, daily.json and {len(figures)} figures")
    return 0


def cmd_beyond(a: argparse.Namespace) -> int:
    from sim.beyond import beyond_cells, bound, offline_cells, results_json, write_report

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    sims = {name: simulator(name, a.simulator_reading, not a.continuous) for name in SIMULATORS}
    cells = beyond_cells(sims)
    if a.offline_share:
        cells += offline_cells(cells, a.offline_share, a.spell_days)
    t0 = time.perf_counter()
    results = _run(cells, a)
    bounds = {name: bound(sim, a.seed, a.runs, a.chunk) for name, sim in sims.items()}
    elapsed = time.perf_counter() - t0
    data = results_json(results, bounds, a.runs, a.seed)
    (out / "results.json").write_text(json.dumps(data, indent=2) + "\n")
    settings = {"pattern reading": a.simulator_reading, "rewards": "continuous" if a.continuous else "integer steps",
                "workers": str(a.workers), "engine time": f"{elapsed:.1f} s for {len(cells)} cells and the bounds"}
    write_report(out / "report.md", data, settings)
    print(f"{len(cells)} cells x {a.runs:,} runs in {elapsed:.1f} s; peak RSS {_peak_rss_mb():.0f} MB; "
          f"wrote {out}/results.json, report.md")
    return 0


def cmd_pooled(a: argparse.Namespace) -> int:
    from sim.pooled import (
        PERSONALIZED,
        POOLED_STRATEGIES,
        cohort_bound,
        cohort_fixed_arm,
        pooled_cells,
        results_json,
        write_report,
    )

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    hs = _floats(a.heterogeneity)
    strategies = list(POOLED_STRATEGIES) if a.strategies is None else [s for s in a.strategies if s]
    personalized = list(PERSONALIZED) if a.personalized is None else [s for s in a.personalized if s]
    names = SIMULATORS if a.simulators is None else tuple(a.simulators.split(","))
    cells = pooled_cells(hs, strategies, not a.continuous, personalized=personalized, simulators=names)
    chunk = a.chunk if a.chunk is not None else max(1, DEFAULT_CHUNK // a.cohort) * a.cohort
    t0 = time.perf_counter()
    results = {}
    for days in sorted({int(x) for x in a.enroll_days.split(",")}):
        results[days] = run(cells, a.seed, a.runs, workers=a.workers, chunk=chunk, scheduler=a.scheduler,
                            progress=False if a.no_progress else None, cohort=a.cohort, refresh_days=a.refresh_days,
                            enroll_days=days)
    engine_s = time.perf_counter() - t0
    sims = {(name, h): simulator(name, integer=not a.continuous, heterogeneity=h) for name in names for h in hs}
    bounds = {k: cohort_bound(sim, a.seed, a.runs, a.cohort, chunk) for k, sim in sims.items()}
    fixed = {k: cohort_fixed_arm(sim, a.seed, a.runs, a.cohort, chunk) for k, sim in sims.items()}
    elapsed = time.perf_counter() - t0
    n_cells = len(cells) * len(results)
    settings = {"rewards": "continuous" if a.continuous else "integer steps",
                "forced exploration": "no (1 pull); the personalizing cells none",
                "prior refreshed every": f"{a.refresh_days} day(s)", "workers": a.workers, "chunk": chunk,
                "enrollment windows (days)": ", ".join(str(d) for d in results),
                "time": f"{elapsed:.1f} s ({engine_s:.1f} s engine for {n_cells} cells, "
                        f"{a.runs * 70 * n_cells / engine_s / 1e6:.2f} M decisions/s)"}
    data = results_json(results, bounds, fixed, a.runs, a.cohort, a.seed, settings)
    (out / "results.json").write_text(json.dumps(data, indent=2) + "\n")
    write_report(out / "report.md", data)
    print(f"{n_cells} cells x {a.runs:,} runs in {elapsed:.1f} s; peak RSS {_peak_rss_mb():.0f} MB; "
          f"wrote {out}/results.json, report.md")
    return 0


def cmd_table1(a: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    fit = backward_elimination(Simulator("pattern").stream(a.seed, a.days))
    print(f"OLS with intercept of S_t on lags 1..7 over one {a.days:,}-day stream of the pattern simulator "
          f"(seed {a.seed}, {time.perf_counter() - t0:.1f} s); backward elimination at p < 0.05.")
    print(f"eliminated: {', '.join(f'lag{x}' for x in fit.eliminated) or 'none'}; intercept {fit.intercept:.1f}")
    print(f"{'feature':8} {'ours':>8} {'p':>10} {'paper sim.':>11} {'MTurk':>8}")
    for lag in range(1, 8):
        key = f"lag{lag}"
        ours = f"{fit.coef[lag]:8.4f} {fit.pvalues[lag]:10.1e}" if lag in fit.coef else f"{'-':>8} {'-':>10}"
        paper = TABLE1["step_simulator"].get(key)
        turk = TABLE1["mechanical_turk"].get(key)
        paper_col = f"{paper:11.4f}" if paper is not None else f"{'-':>11}"
        turk_col = f"{turk:8.4f}" if turk is not None else f"{'-':>8}"
        print(f"S_t-{lag:<4} {ours} {paper_col} {turk_col}")
    if a.out:
        Path(a.out).write_text(json.dumps({
            "days": a.days, "seed": a.seed,
            "kept": {f"lag{k}": v for k, v in fit.coef.items()},
            "eliminated": [f"lag{k}" for k in fit.eliminated],
            "pvalues": {f"lag{k}": v for k, v in fit.pvalues.items()},
        }, indent=2) + "\n")
    return 0


def cmd_tune(a: argparse.Namespace) -> int:
    given = {"ucb1": a.grid_c, "egreedy": a.grid_egreedy, "edecr": a.grid_edecr,
             "thompson": a.grid_thompson, "thompson_reg": a.grid_thompson}
    grid = {s: given[s] or TUNE_GRID[s] for s in a.only}
    sims = SIMULATORS if a.simulator == "both" else (a.simulator,)
    report: dict[str, Any] = {"runs": a.runs, "seed": a.seed, "forced": a.forced, "simulators": {}}
    for name in sims:
        sim = simulator(name, a.simulator_reading, not a.continuous)
        cells = [cell(s, sim, a.forced, param=v, name=f"{s}={v:g}") for s, values in grid.items() for v in values]
        results = _run(cells, a)
        entry: dict[str, Any] = {}
        print(f"\n{name} simulator, {a.runs:,} runs per value, {'forced' if a.forced else 'no forced'} exploration"
              f" (overall mean, SE in brackets)")
        for s in grid:
            rows = [(r.cell.name.split("=")[1], r) for r in results if r.cell.name.startswith(s + "=")]
            best = max(rows, key=lambda x: x[1].overall)
            used = THOMPSON_SCALE[name] if s.startswith("thompson") else TABLE5[name][s]
            print(f"  {s:8} " + "  ".join(f"{v}:{r.overall:.1f}" for v, r in rows))
            print(f"  {'':8} best {best[0]} ({best[1].overall:.1f} ({best[1].overall_se:.1f}));"
                  f" {'default' if s.startswith('thompson') else 'Table 5'}: {used:g}")
            entry[s] = {"best": float(best[0]), ("default" if s.startswith("thompson") else "table5"): used,
                        "overall": {v: r.overall for v, r in rows}, "overall_se": {v: r.overall_se for v, r in rows}}
        report["simulators"][name] = entry
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


POOLING_ON = PoolingConfig(kind="empirical_bayes")


def cmd_bench(a: argparse.Namespace) -> int:
    from sim.context import ContextModel
    from sim.context_cells import named_cell

    sim = simulator("stationary", integer=not a.continuous, context=ContextModel() if a.context else None)
    rates: dict[str, float] = {}
    where = f"the Dask cluster at {a.scheduler}" if a.scheduler else f"{a.workers} workers"
    print(f"{a.runs:,} runs x 70 days, {'contextual ' if a.context else ''}stationary simulator, no forced exploration, {where}, "
          f"median of {a.repeat}; wall-clock decisions/s (decisions per CPU-second in brackets)"
          + (f"; cohort mode, cohorts of {a.cohort:,}, each strategy unpooled then pooled" if a.cohort else ""))
    if any(":" in s for s in a.strategies) and not a.cohort and not a.context:
        print("bench: a personalizing cell (strategy:model) needs --cohort", file=sys.stderr)
        return 2
    from sim.pooled import personalized_cell

    variants = [(s, None) for s in a.strategies] if not a.cohort else [
        (s, pool) for s in a.strategies
        for pool in ((POOLING_ON,) if ":" in s else (None, POOLING_ON))]
    for s, pool in variants:
        label = s if not a.cohort or ":" in s else f"{s}{' pooled' if pool else ''}"
        one = (named_cell(s, sim) if a.context else personalized_cell(s, sim) if ":" in s
               else cell(s, sim, False, pooling=pool))
        walls, cpus = [], []
        for _ in range(a.repeat):
            c0 = _cpu()
            t0 = time.perf_counter()
            run([one], a.seed, a.runs, workers=a.workers,
                chunk=a.chunk if not a.cohort else max(1, a.chunk // a.cohort) * a.cohort, progress=False,
                scheduler=a.scheduler, cohort=a.cohort, refresh_days=a.refresh_days, enroll_days=a.enroll_days)
            walls.append(time.perf_counter() - t0)
            cpus.append(_cpu() - c0)
        decisions = a.runs * sim.horizon
        rates[label] = decisions / statistics.median(walls)
        ratio = f"  x{rates[label] / rates[s]:.2f} of unpooled" if pool and ":" not in s else ""
        print(f"  {label:20} {rates[label] / 1e6:7.2f} M/s  ({decisions / statistics.median(cpus) / 1e6:.2f} M/CPU-s)"
              f"{ratio}")
    print(f"peak RSS {_peak_rss_mb():.0f} MB")
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": a.runs, "cohort": a.cohort, "decisions_per_s": rates}, indent=2)
                                + "\n")
    return 0


def _cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def cmd_burnin(a: argparse.Namespace) -> int:
    burn_ins = tuple(int(x) for x in _floats(a.burn_ins))
    rows = burn_in_profile(a.seed, a.blocks, burn_ins, a.reference)
    print(f"pattern simulator from Gamma primes, {a.blocks * BLOCK:,} runs: mean of a run's 70-day window "
          f"after b burn-in days minus the same runs' mean over days {a.reference + 1}..{a.reference + 280}")
    for b, d, se in rows:
        print(f"  b = {b:4d}: {d:+8.1f} ({se:.1f})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("reproduce", help="Tables 3-4, Figs. 1-5 and the verdicts on the paper's claims")
    _engine_args(p, 1_000_000)
    _regression_args(p)
    p.add_argument("--out", required=True)
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("beyond", help="UCB over the regression oracle, Thompson sampling, floors, the bound")
    _engine_args(p, 100_000)
    p.add_argument("--out", required=True)
    p.add_argument("--offline-share", type=float, default=0.0,
                   help="also run every cell with offline spells on this share of the days (sim.field)")
    p.add_argument("--spell-days", type=int, default=3, help="the length of an offline spell (1..14 days)")
    p.set_defaults(func=cmd_beyond)

    p = sub.add_parser("pooled", help="learning across players: pooled vs unpooled at several heterogeneities")
    p.add_argument("--runs", type=int, default=65_000)
    p.add_argument("--cohort", type=int, default=1000, help="players per cohort (runs a multiple of it)")
    p.add_argument("--heterogeneity", default="0,0.1,0.2", help="comma-separated h (each player's arm shift "
                   "~ U(-h, h))")
    p.add_argument("--refresh-days", type=int, default=1, help="recompute the prior every k days")
    p.add_argument("--strategies", type=lambda s: s.split(","),
                   help="unpooled and pooled cells (default: the paper's and thompson; '' for none)")
    p.add_argument("--personalized", type=lambda s: s.split(","),
                   help="personalizing cells, strategy:model[:min_players] (default: kg:arms:100,"
                   "kg:effects:100,greedy:effects:100; '' for none)")
    p.add_argument("--simulators", help="comma-separated (default: stationary,pattern)")
    p.add_argument("--enroll-days", default="1", help="comma-separated enrollment windows in days (1: every "
                   "cohort starts together; 56: over 8 weeks); each window runs every cell")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=DEFAULT_WORKERS)
    add_scheduler_option(p)
    p.add_argument("--chunk", type=int, help="runs per chunk, a multiple of the cohort size")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--continuous", action="store_true", help="real-valued rewards instead of integer steps")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_pooled)

    p = sub.add_parser("table1", help="OLS with backward elimination over one pattern-simulator stream")
    p.add_argument("--days", type=int, default=500_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    p.set_defaults(func=cmd_table1)

    p = sub.add_parser("tune", help="the paper's parameter sweep (C for UCB1, epsilon for the others)")
    _engine_args(p, 100_000)
    p.add_argument("--simulator", choices=("both", *SIMULATORS), default="both")
    p.add_argument("--forced", action="store_true", help="four forced pulls per arm (default one)")
    p.add_argument("--grid-c", type=_floats)
    p.add_argument("--grid-egreedy", type=_floats)
    p.add_argument("--grid-edecr", type=_floats)
    p.add_argument("--grid-thompson", type=_floats, help="Thompson's posterior scale")
    p.add_argument("--only", type=lambda s: s.split(","), default=["ucb1", "egreedy", "edecr"],
                   help=f"strategies to tune, of {','.join(TUNE_GRID)}")
    p.add_argument("--json")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("bench", help="decisions per second per strategy, simulator included")
    _engine_args(p, 32 * BLOCK)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--strategies", type=lambda s: s.split(","), default=list(STRATEGIES))
    p.add_argument("--cohort", type=int, help="cohort mode: each strategy unpooled and pooled, cohorts of this size")
    p.add_argument("--refresh-days", type=int, default=1, help="cohort mode: the prior's refresh period")
    p.add_argument("--enroll-days", type=int, default=1, help="cohort mode: each cohort enrolls over this many days")
    p.add_argument("--context", action="store_true", help="the contextual stationary simulator (sim/context.py); "
                   "strategies may name contextual cells (sim context's names): egreedy_reg:indicator (the three "
                   "features, indicator arm effects), egreedy_reg:indicator:weekend (and the weekend interaction)")
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("burnin", help="how many AR days the window reading must discard")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--blocks", type=int, default=50)
    p.add_argument("--burn-ins", default="0,10,25,50,75,100,150,200")
    p.add_argument("--reference", type=int, default=400)
    p.set_defaults(func=cmd_burnin)

    add_replay_commands(sub)  # replay, load: sim/replay/cli.py
    add_ope_command(sub)  # ope: sim/ope.py
    add_context_command(sub, _engine_args)  # context: sim/context_cells.py

    a = parser.parse_args(argv)
    try:
        return int(a.func(a))
    except ClusterError as e:
        print(f"python -m sim {a.command}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
