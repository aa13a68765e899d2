"""``python -m sim beyond``: strategies the paper leaves as future work or does not have.

Both simulators x both forced settings x ``BEYOND`` (UCB1 / UCBT over the regression oracle,
Thompson sampling over either oracle) x ``FLOORS``, plus the paper's best printed cell of each
simulator (run here on the same runs) and the always-best-arm bound (every day the arm with the
highest expected reward, on the same step streams).

With ``--offline-share F`` every cell is also run with offline spells (``sim.field``: the backend
cannot reach Stride on F of the days, in spells of ``--spell-days`` days, and uses the plan it
fetched before the spell), on the same runs; the report gives what the spells cost.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sim.engine import DEFAULT_CHUNK, LAST_DAYS, Cell, CellResult
from sim.experiments import BEYOND, FORCED_PULLS, SIMULATORS, cell
from sim.field import Field
from sim.paper import TABLE3_4
from sim.simulators import ARM_HIGH, ARM_LOW, Simulator

__all__ = ["FLOORS", "OFFLINE_SUFFIX", "Bound", "beyond_cells", "bound", "offline_cells", "paper_best", "results_json",
           "write_report"]

OFFLINE_SUFFIX = "+offline"

FLOORS = (0.0, 0.05)


def paper_best(sim: str) -> tuple[bool, str, float]:
    """The paper's best printed cell of ``sim`` by overall mean: (forced, strategy, printed overall)."""
    key = max((k for k in TABLE3_4 if k[0] == sim), key=lambda k: TABLE3_4[k][0])
    return key[1], key[2], TABLE3_4[key][0]


def beyond_cells(sims: dict[str, Simulator]) -> list[Cell]:
    cells = []
    for name in SIMULATORS:
        forced, strategy, _ = paper_best(name)
        cells.append(cell(strategy, sims[name], forced, name=f"paper_best:{strategy}"))
        for forced in (False, True):
            for s in BEYOND:
                for f in FLOORS:
                    cells.append(cell(s, sims[name], forced, min_propensity=f, name=s))
    return cells


def offline_cells(cells: Sequence[Cell], share: float, spell_days: int) -> list[Cell]:
    """Each cell again with offline spells of ``share`` of the days (``sim.field.Field``)."""
    field = Field(offline_share=share, spell_days=spell_days)
    return [dataclasses.replace(c, field=field, name=c.name + OFFLINE_SUFFIX) for c in cells]


class Bound:
    """Per-run means of the always-best-arm policy: overall and last 7 days, with SEs."""

    def __init__(self, overall: float, overall_se: float, last7: float, last7_se: float) -> None:
        self.overall, self.overall_se, self.last7, self.last7_se = overall, overall_se, last7, last7_se


def bound(sim: Simulator, seed: int, runs: int, chunk: int = DEFAULT_CHUNK, fixed: bool = False) -> Bound:
    """The always-best-arm bound over runs 0..runs-1 (the engine's step streams for those runs);
    with a context model (``Simulator.context``) the per-context bound: every day the arm best in
    that day's context for that run (``Simulator.best_arms_by_day``); ``fixed``: the population's
    best arm (C) every day instead, on the same rewards."""
    best = int(np.argmax((ARM_LOW + ARM_HIGH) / 2))
    sums = [0.0, 0.0, 0.0, 0.0]
    parts: list[list[float]] = [[], [], [], []]
    for first in range(0, runs, chunk):
        n = min(chunk, runs - first)
        steps, adjust = sim.range_streams(seed, first, n)
        ids = np.arange(first, first + n)
        mod = sim.moderation(sim.contexts(seed, ids))
        if mod is None:
            rewards = np.stack([sim.rewards(steps[t], adjust[t], np.full(n, best, dtype=np.int64))
                                for t in range(steps.shape[0])])
        else:
            shifts = sim.shifts(seed, ids)
            arms = np.full((steps.shape[0], n), best, dtype=np.int64) if fixed else sim.best_arms_by_day(shifts, mod, n)
            rewards = np.stack([sim.rewards(steps[t], adjust[t], arms[t], shifts, mod[t])
                                for t in range(steps.shape[0])])
        overall, last = rewards.mean(axis=0), rewards[-LAST_DAYS:].mean(axis=0)
        for j, v in enumerate((overall, overall**2, last, last**2)):
            parts[j].append(math.fsum(v))
    sums = [math.fsum(p) for p in parts]

    def mean_se(s1: float, s2: float) -> tuple[float, float]:
        mean = s1 / runs
        return mean, math.sqrt(max(s2 - s1 * mean, 0.0) / (runs - 1) / runs)

    return Bound(*mean_se(sums[0], sums[1]), *mean_se(sums[2], sums[3]))


def _entry(r: CellResult) -> dict[str, Any]:
    field = r.cell.field
    return {"simulator": r.cell.simulator.name, "forced": r.cell.config.forced_pulls == FORCED_PULLS[True],
            "strategy": r.cell.name.removeprefix("paper_best:").removesuffix(OFFLINE_SUFFIX),
            "min_propensity": r.cell.config.min_propensity,
            "offline_share": field.offline_share if field is not None else 0.0,
            "spell_days": field.spell_days if field is not None else 0,
            "paper_best": r.cell.name.startswith("paper_best:"),
            "overall": r.overall, "overall_se": r.overall_se, "last7": r.last7, "last7_se": r.last7_se}


def results_json(results: Sequence[CellResult], bounds: dict[str, Bound], runs: int, seed: int) -> dict[str, Any]:
    return {
        "runs": runs, "seed": seed,
        "cells": [_entry(r) for r in results],
        "bound": {k: b.overall for k, b in bounds.items()},
        "bound_detail": {k: vars(b) for k, b in bounds.items()},
        # the population-best fixed arm: with players alike, the always-best-arm policy itself
        "fixed_arm": {k: b.overall for k, b in bounds.items()},
        "paper_best": {s: dict(zip(("forced", "strategy", "printed_overall"), paper_best(s), strict=True))
                       for s in SIMULATORS},
    }


def _z(a: float, a_se: float, b: float, b_se: float) -> float:
    se = math.hypot(a_se, b_se)
    return (a - b) / se if se > 0 else math.inf


def _offline_section(cells: list[dict[str, Any]], offline: list[dict[str, Any]]) -> list[str]:
    """What offline spells cost each cell: overall without minus with (same runs)."""
    f = offline[0]
    lines = ["## Offline spells", "",
             f"Every cell again with the backend offline on {f['offline_share']:.0%} of the days, in spells of "
             f"{f['spell_days']} days, using the plan it fetched before each spell (the same runs). Cost = overall "
             "without spells minus with them, in steps per day; the combined SE treats the two as independent, "
             "so it overstates the paired difference's.", "",
             "| simulator | forced | strategy | f | overall | with spells | cost (SE) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    key = ("simulator", "forced", "strategy", "min_propensity", "paper_best")
    plain = {tuple(c[k] for k in key): c for c in cells}
    for c in offline:
        p = plain.get(tuple(c[k] for k in key))
        if p is None:
            continue
        se = math.hypot(p["overall_se"], c["overall_se"])
        lines.append(f"| {c['simulator']} | {'yes' if c['forced'] else 'no'} | {c['strategy']}"
                     f"{' (paper best)' if c['paper_best'] else ''} | {c['min_propensity']:g} | {p['overall']:.1f} "
                     f"| {c['overall']:.1f} | {p['overall'] - c['overall']:+.1f} ({se:.1f}) |")
    return [*lines, ""]


def write_report(path: Path, data: dict[str, Any], settings: dict[str, str]) -> None:
    offline = [c for c in data["cells"] if c.get("offline_share")]
    cells = [c for c in data["cells"] if not c.get("offline_share")]
    lines = [f"# Beyond the paper: {data['runs']:,} runs, seed {data['seed']}", ""]
    lines += [f"- {k}: {v}" for k, v in settings.items()] + [""]
    for sim in SIMULATORS:
        b = data["bound_detail"][sim]
        best = next(c for c in cells if c["simulator"] == sim and c["paper_best"])
        printed = data["paper_best"][sim]["printed_overall"]
        lines += [f"## {sim} simulator", "",
                  f"Paper's best printed cell: {best['strategy']} ({'forced' if best['forced'] else 'no forced'}), "
                  f"printed {printed:.1f}; here {best['overall']:.1f} ({best['overall_se']:.1f}). "
                  f"Always-best-arm bound: {b['overall']:.1f} ({b['overall_se']:.1f}), last 7 days "
                  f"{b['last7']:.1f} ({b['last7_se']:.1f}). The population-best fixed arm (every player C "
                  "every day) is the same policy here: the paper's players respond alike, so there is no "
                  "personalization headroom (`sim pooled` reports it for players who differ).", "",
                  "| forced | strategy | f | overall (SE) | last 7 (SE) | vs paper best here | vs printed | vs bound |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for c in (c for c in cells if c["simulator"] == sim):
            z = _z(c["overall"], c["overall_se"], best["overall"], best["overall_se"])
            lines.append(
                f"| {'yes' if c['forced'] else 'no'} | {c['strategy']}{' (paper best)' if c['paper_best'] else ''} "
                f"| {c['min_propensity']:g} | {c['overall']:.1f} ({c['overall_se']:.1f}) "
                f"| {c['last7']:.1f} ({c['last7_se']:.1f}) | {c['overall'] - best['overall']:+.1f} ({z:+.1f} SE) "
                f"| {c['overall'] - printed:+.1f} | {100 * (c['overall'] / b['overall'] - 1):+.2f} % |")
        lines += ["", "Price of the floor (overall at f = 0 minus at f = 0.05; combined SE):", ""]
        for forced in (False, True):
            for s in BEYOND:
                pair = {c["min_propensity"]: c for c in cells if c["simulator"] == sim and c["forced"] == forced
                        and c["strategy"] == s and not c["paper_best"]}
                if set(FLOORS) <= set(pair):
                    lo, hi = pair[FLOORS[0]], pair[FLOORS[1]]
                    se = math.hypot(lo["overall_se"], hi["overall_se"])
                    lines.append(f"- {'forced' if forced else 'no forced'}, {s}: "
                                 f"{lo['overall'] - hi['overall']:+.1f} ({se:.1f})")
        top = max((c for c in cells if c["simulator"] == sim and not c["paper_best"]), key=lambda c: c["overall"])
        z = _z(top["overall"], top["overall_se"], best["overall"], best["overall_se"])
        lines += ["", f"Best cell here: {top['strategy']} ({'forced' if top['forced'] else 'no forced'}, "
                  f"f = {top['min_propensity']:g}) {top['overall']:.1f}: {z:+.1f} combined SE against the paper's "
                  f"best cell run here (aim: > +2), {100 * (1 - top['overall'] / b['overall']):.2f} % below the bound "
                  f"(aim: within 2 %).", ""]
    if offline:
        lines += _offline_section(cells, offline)
    path.write_text("\n".join(lines) + "\n")
