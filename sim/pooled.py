"""``python -m sim pooled``: learning across players, pooled against unpooled, at several h.

For both simulators and each heterogeneity h (``Simulator.heterogeneity``), the paper's
strategies (Table 5's parameters, no forced exploration) and Thompson sampling are played
unpooled and pooled (``PoolingConfig``: an empirical-Bayes prior per cohort, refreshed after
every study day) on the same runs in the engine's cohort mode, beside the personalizing cells
(``PERSONALIZED``: a strategy over an arm-effect pooling model, no forced phase), next to two
baselines: the per-player always-best-arm bound (every day the arm whose expected reward is
highest for that player) and the population-best fixed arm (every player, every day, the arm
best on average: what an A/B test would roll out). Each cell's share of the personalization
headroom is (cell - fixed) / (bound - fixed). Cohorts start together or enroll over
``enroll_days`` days (the engine's rolling enrollment). Every standard error is over cohorts.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.bandit import BanditConfig, MeanOracleConfig, PoolingConfig, RegressionOracleConfig
from sim.engine import LAST_DAYS, Cell, CellResult
from sim.experiments import SIMULATORS, STRATEGIES, cell, simulator
from sim.simulators import ARM_HIGH, ARM_LOW, ARM_NAMES, ARM_VALUES, Simulator

__all__ = ["PERSONALIZED", "POOLED_STRATEGIES", "Bound", "cohort_bound", "cohort_fixed_arm", "personalized_cell", "personalized_oracle",
           "pooled_cells", "results_json", "write_report"]

POOLED_STRATEGIES = (*STRATEGIES, "thompson")
POOLING = PoolingConfig(kind="empirical_bayes")
# Personalizing cells, "<strategy>:<pooling model>[:<min_players>]": the knowledge gradient
# with the study's horizon ("kg", or "kg<days>" for another horizon; "kgm<pulls>": KG(*) looking
# ahead up to <pulls> observations at once; a suffix "p<day>": a uniformly random pilot pull on
# that study day of each player), the greedy choice
# (epsilon-greedy at 0), UCBT or Thompson sampling (their defaults) over a mean-oracle
# posterior ("arms" / "effects" / "levels") or over the regression oracle's pooled coefficients
# ("reg-indicator": one 0/1 effect per arm; "reg-value": the paper's O_a column; "reg-resid":
# indicator effects with the lag-adjusted random-effects prior, PoolingConfig.coefficients
# "residuals", padding "skip"; optional
# "-l<lags>" (default the paper's 7), "-r<ridge>" (default REG_RIDGE), "-ref<arm>" (default
# REG_REFERENCE) and "-every" (PoolingConfig.coefficients "every"; default "identified")), with no forced phase (a
# new player starts on what the population's prior says is best); min_players (default 2)
# players with data for every arm (every coefficient) before a prior is used.
PERSONALIZED = ("kg:arms:100", "kg:effects:100", "greedy:effects:100")
# The regression cells' ridge (scaled units, rewards / 10,000): a player's own fit with indicator
# arm effects is singular until it has pulled every arm; the penalty makes it usable from its first
# rows (the unpulled arm's effect at 0 with a huge variance), see docs/pooling.md.
REG_RIDGE = 1e-3
_PERSONAL_STRATEGY = {"kg": lambda sim, h: {"kind": "kg", "horizon": h or sim.horizon},
                      "kgm": lambda sim, m: {"kind": "kg", "horizon": sim.horizon, "pulls": m},
                      "greedy": lambda sim, h: {"kind": "egreedy", "epsilon": 0.0},
                      "ucbt": lambda sim, h: {"kind": "ucbt"}, "thompson": lambda sim, h: {"kind": "thompson"}}
_STRATEGY_NAME = re.compile(r"^(kgm|kg|greedy|ucbt|thompson)(\d*)(?:p(\d+))?$")
_REG_MODEL = re.compile(r"^reg-(indicator|value|resid)(?:-l(\d+))?(?:-r([0-9.e+-]+))?(?:-ref([ABC]))?(-every)?$")
# The indicator cells' reference arm (no indicator; the intercept is its level): the arm most
# players play, the population-best C, so that a player who plays only it has its coefficients
# identified (relative to A, only players who pulled A and the other arm would inform B's).
REG_REFERENCE = "C"


def personalized_oracle(model: str) -> tuple[RegressionOracleConfig, str] | None:
    """The regression oracle of a personalizing cell's model token and its pooling's
    ``coefficients`` ("identified", or "every" with the suffix "-every"); None: a mean-oracle model."""
    found = _REG_MODEL.match(model)
    if found is None:
        return None
    effects, lags, ridge, ref, every = found.groups()
    resid = effects == "resid"
    if resid and every:
        raise ValueError("reg-resid has its own coefficients")
    effects = "indicator" if resid else effects
    if ref and effects != "indicator":
        raise ValueError("a reference arm needs indicator arm effects")
    reference = ARM_NAMES.index(ref or REG_REFERENCE) if effects == "indicator" else 0
    oracle = RegressionOracleConfig.model_validate(
        {"kind": "regression", "arm_effects": effects, "lags": int(lags) if lags else 7,
         "ridge": float(ridge) if ridge else REG_RIDGE, "reference_arm": reference,
         **({"padding": "skip"} if resid else {})})
    return oracle, "residuals" if resid else "every" if every else "identified"


def personalized_cell(name: str, sim: Simulator) -> Cell:
    """The cell of a ``PERSONALIZED``-style name in ``sim`` (named ``name``)."""
    strategy, model, *rest = name.split(":") + ([] if ":" in name else [""])
    kind = _STRATEGY_NAME.match(strategy)
    try:
        reg = personalized_oracle(model)
    except ValueError:
        reg, kind = None, None
    known = reg is not None or model in ("arms", "effects", "levels")
    if kind is None or (kind.group(2) and kind.group(1) not in ("kg", "kgm")) or (
            kind.group(1) == "kgm" and not kind.group(2)) or not known or len(rest) > 1 or (
            rest and not rest[0].isdigit()):
        raise ValueError(f"unknown personalizing cell {name!r} (strategy:model[:min_players], e.g. kg:arms:100, "
                         "greedy:reg-indicator-l7:100)")
    horizon = int(kind.group(2)) if kind.group(2) else None
    pooling: dict[str, Any] = {"kind": "empirical_bayes", "model": "levels" if reg is not None else model,
                               "min_players": int(rest[0]) if rest else 2}
    if reg is not None:
        pooling["coefficients"] = reg[1]
    strategy_config = _PERSONAL_STRATEGY[kind.group(1)](sim, horizon)
    if kind.group(3):
        if strategy_config["kind"] != "kg":
            raise ValueError(f"a pilot day needs the knowledge gradient: {name!r}")
        strategy_config["pilot_day"] = int(kind.group(3))
    config = BanditConfig(arm_values=ARM_VALUES, strategy=strategy_config,
                          oracle=reg[0] if reg is not None else MeanOracleConfig(), forced_pulls=0,
                          pooling=PoolingConfig.model_validate(pooling))
    return Cell(name, sim, config)


def pooled_cells(heterogeneity: Sequence[float], strategies: Sequence[str] = POOLED_STRATEGIES,
                 integer: bool = True, pooling: PoolingConfig = POOLING,
                 personalized: Sequence[str] = PERSONALIZED, simulators: Sequence[str] = SIMULATORS) -> list[Cell]:
    """(simulator, h, strategy, unpooled then pooled) cells, then each personalizing cell, in
    that order per (simulator, h)."""
    out = []
    for name in simulators:
        for h in heterogeneity:
            sim = simulator(name, integer=integer, heterogeneity=h)  # type: ignore[arg-type]
            for s in strategies:
                out.append(cell(s, sim, False))
                out.append(cell(s, sim, False, pooling=pooling))
            out.extend(personalized_cell(p, sim) for p in personalized)
    return out


class Bound:
    """The per-player always-best-arm bound: overall and last-7 means with SEs over cohorts."""

    def __init__(self, overall: float, overall_se: float, last7: float, last7_se: float) -> None:
        self.overall, self.overall_se, self.last7, self.last7_se = overall, overall_se, last7, last7_se


def cohort_bound(sim: Simulator, seed: int, runs: int, cohort: int, chunk: int) -> Bound:
    """Each run plays its own best arm (``Simulator.best_arms``) every day on the engine's streams
    of runs 0..runs-1 (with a context model: its best arm in each day's context,
    ``Simulator.best_arms_by_day``); mean and SE over the cohorts' means."""
    return _cohort_means(sim, seed, runs, cohort, chunk, sim.best_arms, by_day=True)


def cohort_fixed_arm(sim: Simulator, seed: int, runs: int, cohort: int, chunk: int) -> Bound:
    """Every run plays the population's best arm (the highest mean adjustment; the players' shifts
    average 0) every day: mean and SE over the cohorts' means."""
    best = int(np.argmax((ARM_LOW + ARM_HIGH) / 2))
    return _cohort_means(sim, seed, runs, cohort, chunk, lambda shifts, n: np.full(n, best, dtype=np.int64))


def _cohort_means(sim: Simulator, seed: int, runs: int, cohort: int, chunk: int,
                  choose: Callable[[Any, int], Any], by_day: bool = False) -> Bound:
    per_chunk = max(1, chunk // cohort) * cohort
    means: list[list[float]] = [[], []]
    for first in range(0, runs, per_chunk):
        n = min(per_chunk, runs - first)
        ids = np.arange(first, first + n)
        steps, adjust = sim.range_streams(seed, first, n)
        shifts = sim.shifts(seed, ids)
        mod = sim.moderation(sim.contexts(seed, ids))
        if by_day:
            arms = sim.best_arms_by_day(shifts, mod, n)
        else:
            arms = np.broadcast_to(choose(shifts, n), steps.shape)
        rewards = np.stack([sim.rewards(steps[t], adjust[t], arms[t], shifts, None if mod is None else mod[t])
                            for t in range(steps.shape[0])])
        overall, last = rewards.sum(axis=0) / steps.shape[0], rewards[-LAST_DAYS:].sum(axis=0) / LAST_DAYS
        for s in range(0, n, cohort):
            means[0].append(math.fsum(overall[s : s + cohort]) / cohort)
            means[1].append(math.fsum(last[s : s + cohort]) / cohort)

    def mean_se(x: list[float]) -> tuple[float, float]:
        g = len(x)
        m = math.fsum(x) / g
        var = max(math.fsum(v * v for v in x) - math.fsum(x) * m, 0.0) / (g - 1) if g > 1 else math.nan
        return m, math.sqrt(var / g)

    return Bound(*mean_se(means[0]), *mean_se(means[1]))


def _model(r: CellResult) -> str | None:
    pooling = r.cell.config.pooling
    return None if pooling is None else pooling.model


def _entry(r: CellResult, enroll_days: int, bound: Bound, fixed: Bound) -> dict[str, Any]:
    room = bound.overall - fixed.overall
    return {"simulator": r.cell.simulator.name, "heterogeneity": r.cell.simulator.heterogeneity,
            "enroll_days": enroll_days, "strategy": r.cell.name, "pooled": r.cell.config.pooling is not None,
            "model": _model(r), "overall": r.overall, "overall_se": r.overall_se, "last7": r.last7,
            "last7_se": r.last7_se, "headroom_share": (r.overall - fixed.overall) / room if room > 0 else None}


def results_json(results: dict[int, Sequence[CellResult]], bounds: dict[tuple[str, float], Bound],
                 fixed: dict[tuple[str, float], Bound], runs: int, cohort: int, seed: int,
                 settings: dict[str, Any]) -> dict[str, Any]:
    """``results``: the cells' results by enrollment window (1: every cohort starts together);
    ``bounds`` / ``fixed``: the per-player bound and the population-best fixed arm by
    (simulator, h), the same for every enrollment (each player's streams are by study day)."""
    out: dict[str, Any] = {"runs": runs, "cohort": cohort, "cohorts": runs // cohort, "seed": seed,
                           "settings": settings, "cells": []}
    for name, table in (("bound", bounds), ("fixed_arm", fixed)):
        out[name] = {}
        out[f"{name}_detail"] = {}
        for (sim, h), b in table.items():
            out[name].setdefault(sim, {})[repr(h)] = b.overall
            out[f"{name}_detail"].setdefault(sim, {})[repr(h)] = vars(b)
    for days, cells in results.items():
        for r in cells:
            key = (r.cell.simulator.name, r.cell.simulator.heterogeneity)
            out["cells"].append(_entry(r, days, bounds[key], fixed[key]))
    return out


def _z(a: dict[str, Any], b: dict[str, Any]) -> float:
    se = math.hypot(a["overall_se"], b["overall_se"])
    return (a["overall"] - b["overall"]) / se if se > 0 else math.inf


def _share(c: dict[str, Any]) -> str:
    return "" if c["headroom_share"] is None else f"{100 * c['headroom_share']:+.1f} %"


def write_report(path: Path, data: dict[str, Any]) -> None:
    cells = data["cells"]
    lines = [f"# Learning across players: {data['runs']:,} runs in {data['cohorts']} cohorts of "
             f"{data['cohort']:,}, seed {data['seed']}", ""]
    lines += [f"- {k}: {v}" for k, v in data["settings"].items()] + [""]
    lines += ["Standard errors (in brackets) are over cohorts. Gap: the cell's overall mean relative to the "
              "per-player always-best-arm bound. Fixed arm: every player the population's best arm every day. "
              "Headroom share: (cell - fixed arm) / (bound - fixed arm). vs fixed: the difference in combined SE. "
              "Enrollment: 1 day, every cohort starts together; d days, each cohort's players start on days "
              "spread evenly over d days.", ""]
    for sim in SIMULATORS:
        for h_key, b in data["bound_detail"].get(sim, {}).items():
            h = float(h_key)
            f = data["fixed_arm_detail"][sim][h_key]
            fixed_cell = {"overall": f["overall"], "overall_se": f["overall_se"]}
            for days in sorted({c["enroll_days"] for c in cells}):
                here = [c for c in cells if c["simulator"] == sim and c["heterogeneity"] == h
                        and c["enroll_days"] == days]
                if not here:
                    continue
                lines += [f"## {sim} simulator, h = {h:g}, enrollment over {days} day{'s' if days > 1 else ''}", "",
                          f"Bound: {b['overall']:.1f} ({b['overall_se']:.1f}); fixed arm: {f['overall']:.1f} "
                          f"({f['overall_se']:.1f}); headroom {b['overall'] - f['overall']:.1f}.", "",
                          "| strategy | pooled | overall (SE) | last 7 (SE) | gap to bound | headroom share "
                          "| vs fixed (z) | pooled - unpooled (z) |",
                          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
                for c in here:
                    twin = next((o for o in here if o["strategy"] == c["strategy"] and not o["pooled"]), None)
                    diff = (f"{c['overall'] - twin['overall']:+.1f} ({_z(c, twin):+.1f})"
                            if c["pooled"] and twin is not None else "")
                    pooled = "no" if not c["pooled"] else c["model"] if c["model"] != "levels" else "yes"
                    lines.append(f"| {c['strategy']} | {pooled} | {c['overall']:.1f} ({c['overall_se']:.1f}) | "
                                 f"{c['last7']:.1f} ({c['last7_se']:.1f}) | "
                                 f"{100 * (c['overall'] / b['overall'] - 1):+.2f} % | {_share(c)} | "
                                 f"{c['overall'] - f['overall']:+.1f} ({_z(c, fixed_cell):+.1f}) | {diff} |")
                top = max(here, key=lambda c: c["overall"])
                lines += ["", f"Best: {top['strategy']} {top['overall']:.1f}, {_z(top, fixed_cell):+.1f} combined SE "
                          f"against the fixed arm, {100 * (1 - top['overall'] / b['overall']):.2f} % below the "
                          f"bound{', headroom share ' + _share(top) if top['headroom_share'] is not None else ''}.", ""]
    path.write_text("\n".join(lines) + "\n")
