"""``python -m sim pooled``: learning across players, pooled against unpooled, at several h.

For both simulators and each heterogeneity h (``Simulator.heterogeneity``), the paper's
strategies (Table 5's parameters, no forced exploration) and Thompson sampling are played
unpooled and pooled (``PoolingConfig``: an empirical-Bayes prior per cohort, refreshed after
every study day) on the same runs in the engine's cohort mode, next to the per-player
always-best-arm bound (every day the arm whose expected reward is highest for that player).
Every standard error is over cohorts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.bandit import PoolingConfig
from sim.engine import LAST_DAYS, Cell, CellResult
from sim.experiments import SIMULATORS, STRATEGIES, cell, simulator
from sim.simulators import Simulator

__all__ = ["POOLED_STRATEGIES", "Bound", "cohort_bound", "pooled_cells", "results_json", "write_report"]

POOLED_STRATEGIES = (*STRATEGIES, "thompson")
POOLING = PoolingConfig(kind="empirical_bayes")


def pooled_cells(heterogeneity: Sequence[float], strategies: Sequence[str] = POOLED_STRATEGIES,
                 integer: bool = True, pooling: PoolingConfig = POOLING) -> list[Cell]:
    """(simulator, h, strategy, unpooled then pooled) cells, in that order."""
    out = []
    for name in SIMULATORS:
        for h in heterogeneity:
            sim = simulator(name, integer=integer, heterogeneity=h)
            for s in strategies:
                out.append(cell(s, sim, False))
                out.append(cell(s, sim, False, pooling=pooling))
    return out


class Bound:
    """The per-player always-best-arm bound: overall and last-7 means with SEs over cohorts."""

    def __init__(self, overall: float, overall_se: float, last7: float, last7_se: float) -> None:
        self.overall, self.overall_se, self.last7, self.last7_se = overall, overall_se, last7, last7_se


def cohort_bound(sim: Simulator, seed: int, runs: int, cohort: int, chunk: int) -> Bound:
    """Each run plays its own best arm (``Simulator.best_arms``) every day on the engine's streams
    of runs 0..runs-1; mean and SE over the cohorts' means."""
    per_chunk = max(1, chunk // cohort) * cohort
    means: list[list[float]] = [[], []]
    for first in range(0, runs, per_chunk):
        n = min(per_chunk, runs - first)
        ids = np.arange(first, first + n)
        steps, adjust = sim.range_streams(seed, first, n)
        shifts = sim.shifts(seed, ids)
        best = sim.best_arms(shifts, n)
        rewards = np.stack([sim.rewards(steps[t], adjust[t], best, shifts) for t in range(steps.shape[0])])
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


def _entry(r: CellResult) -> dict[str, Any]:
    return {"simulator": r.cell.simulator.name, "heterogeneity": r.cell.simulator.heterogeneity,
            "strategy": r.cell.name, "pooled": r.cell.config.pooling is not None,
            "overall": r.overall, "overall_se": r.overall_se, "last7": r.last7, "last7_se": r.last7_se}


def results_json(results: Sequence[CellResult], bounds: dict[tuple[str, float], Bound], runs: int, cohort: int,
                 seed: int, settings: dict[str, Any]) -> dict[str, Any]:
    bound: dict[str, dict[str, float]] = {}
    detail: dict[str, dict[str, dict[str, float]]] = {}
    for (sim, h), b in bounds.items():
        bound.setdefault(sim, {})[repr(h)] = b.overall
        detail.setdefault(sim, {})[repr(h)] = vars(b)
    return {"runs": runs, "cohort": cohort, "cohorts": runs // cohort, "seed": seed, "settings": settings,
            "cells": [_entry(r) for r in results], "bound": bound, "bound_detail": detail}


def _z(a: dict[str, Any], b: dict[str, Any]) -> float:
    se = math.hypot(a["overall_se"], b["overall_se"])
    return (a["overall"] - b["overall"]) / se if se > 0 else math.inf


def write_report(path: Path, data: dict[str, Any]) -> None:
    cells = data["cells"]
    lines = [f"# Learning across players: {data['runs']:,} runs in {data['cohorts']} cohorts of "
             f"{data['cohort']:,}, seed {data['seed']}", ""]
    lines += [f"- {k}: {v}" for k, v in data["settings"].items()] + [""]
    lines += ["Standard errors (in brackets) are over cohorts. Gap: the cell's overall mean relative to the "
              "per-player always-best-arm bound.", ""]
    for sim in SIMULATORS:
        for h_key, b in data["bound_detail"].get(sim, {}).items():
            h = float(h_key)
            here = [c for c in cells if c["simulator"] == sim and c["heterogeneity"] == h]
            lines += [f"## {sim} simulator, h = {h:g}", "",
                      f"Bound: {b['overall']:.1f} ({b['overall_se']:.1f}), last 7 days {b['last7']:.1f} "
                      f"({b['last7_se']:.1f}).", "",
                      "| strategy | pooled | overall (SE) | last 7 (SE) | gap to bound | pooled - unpooled (z) |",
                      "| --- | --- | --- | --- | --- | --- |"]
            for c in here:
                twin = next((o for o in here if o["strategy"] == c["strategy"] and not o["pooled"]), None)
                diff = (f"{c['overall'] - twin['overall']:+.1f} ({_z(c, twin):+.1f})"
                        if c["pooled"] and twin is not None else "")
                lines.append(f"| {c['strategy']} | {'yes' if c['pooled'] else 'no'} | {c['overall']:.1f} "
                             f"({c['overall_se']:.1f}) | {c['last7']:.1f} ({c['last7_se']:.1f}) | "
                             f"{100 * (c['overall'] / b['overall'] - 1):+.2f} % | {diff} |")
            pooled = [c for c in here if c["pooled"]]
            unpooled = [c for c in here if not c["pooled"]]
            if pooled and unpooled:
                bp = max(pooled, key=lambda c: c["overall"])
                bu = max(unpooled, key=lambda c: c["overall"])
                gap = 100 * (1 - bp["overall"] / b["overall"])
                lines += ["", f"Best pooled: {bp['strategy']} {bp['overall']:.1f}, {gap:.2f} % below the bound"
                          f"{' (target at h = 0: within 1 %)' if h == 0 else ''}; best unpooled: {bu['strategy']} "
                          f"{bu['overall']:.1f}; difference {bp['overall'] - bu['overall']:+.1f} = {_z(bp, bu):+.1f} "
                          f"combined SE (target: not below -2).", ""]
    path.write_text("\n".join(lines) + "\n")
