"""``python -m sim context``: contextual cells against their non-contextual twins, and the bound.

In the contextual variant of both simulators (``sim.context.ContextModel``: weekend, weather and
rain move the base steps, weekend and weather the arms' ranges, so that the best arm differs by
context for some players), each contextual cell - a strategy over the regression oracle (the
paper's 7 lags) with the features weekend / weather / rain (``CONTEXT_FEATURES``), ``arm_effects``
value or indicator, with or without the interactions of weekend and weather (``VARIANTS``) - is
played on the same runs as its twin: the same strategy over the same oracle without context
(``_reg`` cells, the paper's regression oracle). The report gives the per-context bound (every day
the arm best in that day's context for that player, ``sim.beyond.bound``), the population-best
fixed arm (C every day), each contextual cell against its twin (difference and combined SE) and
every cell's gap to the bound in %.

Where it fits: without ``--cohort`` players are independent (no pooling), so the comparison is
over runs, as ``sim beyond``'s; it has its own command because its simulators, bound and twins
differ from the paper's (``sim beyond``'s cells stay the paper simulators', ``sim pooled``'s the
paper simulators with heterogeneity shifts).

Pooled cells (``--cohort``, the engine's cohort mode, the prior refreshed daily as in ``sim
pooled``): a personalizing cell of ``sim.pooled.personalized_cell`` over the pooled regression
oracle (``strategy:reg-<effects>[-l<lags>...][:min_players]``) is the twin, and
``<that name>@ctx[:feature+feature]`` the same cell with the three features (and the
interactions): same strategy, same pooling, same lags, ridge and reference arm. The bound and the
fixed arm are then ``sim.pooled.cohort_bound`` / ``cohort_fixed_arm`` (per context, SEs over
cohorts), and every SE is over cohorts.

Thompson sampling runs with value arm effects only among the unpooled cells (``context_cells``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.bandit import BanditConfig, RegressionOracleConfig
from sim.beyond import bound
from sim.context import CONTEXT_FEATURES, ContextModel
from sim.engine import Cell, CellResult, run
from sim.experiments import SIMULATORS, cell, simulator
from sim.pooled import cohort_bound, cohort_fixed_arm, personalized_cell
from sim.simulators import Simulator

__all__ = ["STRATEGIES", "TWIN_STRATEGIES", "VARIANTS", "add_context_command", "context_cells", "contextual_oracle", "named_cell",
           "pooled_context_cell", "results_json", "write_report"]

TWIN_STRATEGIES = ("ucbt_reg", "egreedy_reg", "thompson_reg")
STRATEGIES = TWIN_STRATEGIES
# (arm_effects, interactions): every contextual oracle of the grid.
VARIANTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("value", ()), ("value", ("weekend", "weather")), ("indicator", ()), ("indicator", ("weekend", "weather")))
INTERACTIONS = ("weekend", "weather")


def contextual_oracle(arm_effects: str, interactions: Sequence[str] = (), ridge: float = 0.0,
                      features: Sequence[str] = ("weekend", "weather", "rain")) -> RegressionOracleConfig:
    """The paper's regression oracle (7 lags, intercept, zero padding) with the simulated context's
    features (missing defaults, never used: every value is sent)."""
    declared = [f.model_dump(mode="json") for f in CONTEXT_FEATURES if f.name in features]
    return RegressionOracleConfig.model_validate({"context": declared, "arm_effects": arm_effects,
                                                  "interactions": list(interactions), "ridge": ridge})


def named_cell(name: str, sim: Simulator, forced: bool = False) -> Cell:
    """The cell of a ``variant_name``-style name, ``strategy[:arm_effects[:feature+feature]]``
    (a bare strategy: its twin, without context), in ``sim``."""
    strategy, *rest = name.split(":")
    if not rest:
        return cell(strategy, sim, forced, name=name)
    if len(rest) > 2 or rest[0] not in ("value", "indicator"):
        raise ValueError(f"unknown contextual cell {name!r} (strategy:value|indicator[:feature+feature])")
    inter = tuple(x for x in rest[1].split("+") if x) if len(rest) == 2 else ()
    return cell(strategy, sim, forced, regression=contextual_oracle(rest[0], inter), name=name)


def variant_name(strategy: str, arm_effects: str, interactions: Sequence[str]) -> str:
    return f"{strategy}:{arm_effects}" + (f":{'+'.join(interactions)}" if interactions else "")


def context_cells(sims: dict[str, Simulator], strategies: Sequence[str] = STRATEGIES,
                  variants: Sequence[tuple[str, tuple[str, ...]]] = VARIANTS, ridge: float = 0.0,
                  forced: bool = False) -> list[Cell]:
    """Per simulator and strategy: the twin (no context) then each contextual variant (Thompson:
    value arm effects only)."""
    out = []
    for sim in sims.values():
        for s in strategies:
            out.append(cell(s, sim, forced, name=s))
            for effects, inter in variants:
                if s.startswith("thompson") and effects != "value":
                    continue
                out.append(cell(s, sim, forced, regression=contextual_oracle(effects, inter, ridge),
                                name=variant_name(s, effects, inter)))
    return out


CONTEXT_MARK = "@ctx"


def pooled_context_cell(name: str, sim: Simulator) -> Cell:
    """A pooled cell in ``sim``: a personalizing cell's name over the regression oracle (its
    twin, ``sim.pooled.personalized_cell``), or that name + ``@ctx[:feature+feature]``: the twin's
    config with the three features of the simulated context and those interactions."""
    base, mark, rest = name.partition(CONTEXT_MARK)
    twin = personalized_cell(base, sim)
    oracle = twin.config.oracle
    if not isinstance(oracle, RegressionOracleConfig):
        raise ValueError(f"pooled contextual cells need a regression model (reg-indicator..., reg-value...): {name!r}")
    if not mark:
        return twin
    if rest and not rest.startswith(":"):
        raise ValueError(f"unknown pooled contextual cell {name!r} (<personalizing cell>@ctx[:feature+feature])")
    inter = [x for x in rest[1:].split("+") if x]
    ctx = contextual_oracle(oracle.arm_effects, inter)
    oracle_json = {**oracle.model_dump(mode="json"), "context": ctx.model_dump(mode="json")["context"],
                   "interactions": inter}
    config = BanditConfig.model_validate({**twin.config.model_dump(mode="json"), "oracle": oracle_json})
    return Cell(name, sim, config)


def twin_name(name: str) -> str:
    """A cell's non-contextual twin: the name before ``@ctx`` (pooled) or before the first ``:``."""
    return name.partition(CONTEXT_MARK)[0] if CONTEXT_MARK in name else name.split(":")[0]


def pooled_context_cells(sims: dict[str, Simulator], personalized: Sequence[str],
                         interactions: Sequence[tuple[str, ...]] = ((), INTERACTIONS)) -> list[Cell]:
    """Per simulator and personalizing cell: the twin, then the contextual cell with each set of
    interactions (a name with ``@ctx``: that cell alone)."""
    out = []
    for sim in sims.values():
        for p in personalized:
            out.append(pooled_context_cell(p, sim))
            if CONTEXT_MARK in p:
                continue
            out.extend(pooled_context_cell(f"{p}{CONTEXT_MARK}" + (f":{'+'.join(i)}" if i else ""), sim)
                       for i in interactions)
    return out


def _entry(r: CellResult) -> dict[str, Any]:
    oracle = r.cell.config.oracle
    assert isinstance(oracle, RegressionOracleConfig)
    return {"simulator": r.cell.simulator.name, "cell": r.cell.name,
            "twin": twin_name(r.cell.name) if oracle.context else r.cell.name,
            "pooled": r.cell.config.pooling is not None, "contextual": bool(oracle.context), "arm_effects": oracle.arm_effects,
            "interactions": list(oracle.interactions), "features": [f.name for f in oracle.context],
            "overall": r.overall, "overall_se": r.overall_se, "last7": r.last7, "last7_se": r.last7_se}


def results_json(results: Sequence[CellResult], bounds: dict[str, Any], fixed: dict[str, Any], runs: int,
                 seed: int, settings: dict[str, Any], cohort: int | None = None) -> dict[str, Any]:
    return {"runs": runs, "cohort": cohort, "seed": seed, "settings": settings, "cells": [_entry(r) for r in results],
            "bound": {k: vars(b) for k, b in bounds.items()}, "fixed_arm": {k: vars(b) for k, b in fixed.items()}}


def _z(a: dict[str, Any], b: dict[str, Any]) -> float:
    se = math.hypot(a["overall_se"], b["overall_se"])
    return (a["overall"] - b["overall"]) / se if se > 0 else math.inf


def write_report(path: Path, data: dict[str, Any]) -> None:
    cohorts = f" in {data['runs'] // data['cohort']} cohorts of {data['cohort']:,}" if data.get("cohort") else ""
    lines = [f"# Decisions with the day's context: {data['runs']:,} runs{cohorts}, seed {data['seed']}", ""]
    lines += [f"- {k}: {v}" for k, v in data["settings"].items()] + [""]
    lines += ["Contextual simulators (sim/context.py). Bound: every day the arm best in that day's context for "
              "that player. Fixed arm: C every day. Twin: the same strategy over the regression oracle without "
              "context, same runs. Differences in steps per day; z = difference / combined SE (the two treated as "
              "independent, which overstates the paired difference's SE)." + (
                  " Cohort mode: SEs over cohorts; pooled cells share a prior per cohort, refreshed daily; "
                  "a pooled contextual cell (name@ctx[:interactions]) has its pooled twin." if cohorts else ""), ""]
    for sim in SIMULATORS:
        cells = [c for c in data["cells"] if c["simulator"] == sim]
        if not cells:
            continue
        b, f = data["bound"][sim], data["fixed_arm"][sim]
        lines += [f"## {sim} simulator with context", "",
                  f"Per-context bound {b['overall']:.1f} ({b['overall_se']:.1f}); fixed arm C {f['overall']:.1f} "
                  f"({f['overall_se']:.1f}); headroom {b['overall'] - f['overall']:.1f}.", "",
                  "| cell | overall (SE) | last 7 (SE) | vs twin (z) | gap to bound |", "| --- | --- | --- | --- | --- |"]
        for c in cells:
            twin = next((o for o in cells if o["cell"] == c["twin"] and not o["contextual"]), None)
            vs = f"{c['overall'] - twin['overall']:+.1f} ({_z(c, twin):+.1f})" if c["contextual"] and twin else ""
            lines.append(f"| {c['cell']} | {c['overall']:.1f} ({c['overall_se']:.1f}) | {c['last7']:.1f} "
                         f"({c['last7_se']:.1f}) | {vs} | {100 * (c['overall'] / b['overall'] - 1):+.2f} % |")
        ctx = [c for c in cells if c["contextual"]]
        plain = [c for c in cells if not c["contextual"]]
        if ctx and plain:
            top, base = max(ctx, key=lambda c: c["overall"]), max(plain, key=lambda c: c["overall"])
            lines += ["", f"Best contextual cell {top['cell']} {top['overall']:.1f} against the best non-contextual "
                      f"cell {base['cell']} {base['overall']:.1f}: {top['overall'] - base['overall']:+.1f} "
                      f"({_z(top, base):+.1f} combined SE; aim > +3), {100 * (1 - top['overall'] / b['overall']):.2f} % "
                      f"below the per-context bound (aim: within 3 %).", ""]
    path.write_text("\n".join(lines) + "\n")


def cmd_context(a: argparse.Namespace) -> int:
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    model = ContextModel()
    names = SIMULATORS if a.simulators is None else tuple(a.simulators.split(","))
    sims = {n: simulator(n, a.simulator_reading, not a.continuous, context=model) for n in names}  # type: ignore[arg-type]
    variants = VARIANTS if a.variants is None else tuple(
        (v.split(":")[0], tuple(x for x in v.split(":")[1].split("+") if x) if ":" in v else ()) for v in a.variants)
    cells = context_cells(sims, a.strategies, variants, a.reg_ridge, a.forced)
    if a.personalized and not a.cohort:
        raise SystemExit("sim context: pooled cells (--personalized) need --cohort")
    inter = [tuple(x for x in v.split("+") if x and v != "none") for v in a.pooled_interactions]
    cells += pooled_context_cells(sims, a.personalized, inter)
    chunk = a.chunk if not a.cohort else max(1, a.chunk // a.cohort) * a.cohort
    t0 = time.perf_counter()
    results = run(cells, a.seed, a.runs, workers=a.workers, chunk=chunk, scheduler=a.scheduler,
                  progress=False if a.no_progress else None, cohort=a.cohort, refresh_days=1,
                  enroll_days=a.enroll_days)
    engine_s = time.perf_counter() - t0
    bounds: dict[str, Any]
    fixed: dict[str, Any]
    if a.cohort:
        bounds = {n: cohort_bound(sim, a.seed, a.runs, a.cohort, chunk) for n, sim in sims.items()}
        fixed = {n: cohort_fixed_arm(sim, a.seed, a.runs, a.cohort, chunk) for n, sim in sims.items()}
    else:
        bounds = {n: bound(sim, a.seed, a.runs, chunk) for n, sim in sims.items()}
        fixed = {n: bound(sim, a.seed, a.runs, chunk, fixed=True) for n, sim in sims.items()}
    settings = {"rewards": "continuous" if a.continuous else "integer steps", "pattern reading": a.simulator_reading,
                "forced exploration": "yes (4 pulls)" if a.forced else "no (1 pull)", "ridge": a.reg_ridge,
                "context model": repr(model), "workers": a.workers,
                **({"cohort mode": f"cohorts of {a.cohort:,}, prior refreshed every day, enrollment over "
                                   f"{a.enroll_days} day(s), chunk {chunk}"} if a.cohort else {}),
                "engine time": f"{engine_s:.1f} s for {len(cells)} cells "
                               f"({a.runs * 70 * len(cells) / engine_s / 1e6:.2f} M decisions/s)"}
    data = results_json(results, bounds, fixed, a.runs, a.seed, settings, a.cohort)
    (out / "results.json").write_text(json.dumps(data, indent=2) + "\n")
    write_report(out / "report.md", data)
    print(f"{len(cells)} cells x {a.runs:,} runs in {time.perf_counter() - t0:.1f} s; wrote {out}/results.json, "
          "report.md")
    return 0


def add_context_command(sub: Any, engine_args: Any) -> None:
    p = sub.add_parser("context", help="contextual cells vs their non-contextual twins in the contextual simulators")
    engine_args(p, 65_536)
    p.add_argument("--out", required=True)
    p.add_argument("--simulators", help="comma-separated (default: stationary,pattern)")
    p.add_argument("--strategies", type=lambda s: [x for x in s.split(",") if x], default=list(STRATEGIES),
                   help="twins over the regression oracle (default: ucbt_reg,egreedy_reg,thompson_reg)")
    p.add_argument("--variants", type=lambda s: [x for x in s.split(",") if x],
                   help="arm_effects[:feature+feature], e.g. indicator:weekend+weather (default: all four)")
    p.add_argument("--reg-ridge", type=float, default=0.0, help="the contextual oracles' ridge")
    p.add_argument("--forced", action="store_true", help="four forced pulls per arm (default one)")
    p.add_argument("--cohort", type=int, help="cohort mode: players per cohort (runs a multiple of it), the prior "
                   "refreshed daily; SEs over cohorts")
    p.add_argument("--enroll-days", type=int, default=1, help="cohort mode: each cohort enrolls over this many days")
    p.add_argument("--personalized", type=lambda s: [x for x in s.split(",") if x], default=[],
                   help="cohort mode: pooled twins, personalizing cells over the regression oracle (e.g. "
                   "kg:reg-indicator-l1:100), each beside its contextual cells (name@ctx[:interactions]; a name with @ctx: that cell alone)")
    p.add_argument("--pooled-interactions", type=lambda s: [x for x in s.split(",") if x],
                   default=["none", "weekend+weather"],
                   help="the pooled contextual cells' interactions, 'none' or feature+feature (default: both; '' for none)")
    p.set_defaults(func=cmd_context)
