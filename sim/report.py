"""results.json and report.md of a reproduction: our numbers beside the paper's, and verdicts.

The paper's standard errors are not printed; they are estimated as ours scaled to its 1M runs
(SE ~ 1/sqrt(runs)), and a gap is |ours - paper| / sqrt(se_ours^2 + se_paper^2).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.engine import CellResult
from sim.experiments import FIG5_C, SIMULATORS, STRATEGIES
from sim.paper import PAPER_RUNS, TABLE3_4

__all__ = ["Verdict", "gap", "results_json", "verdicts", "write_report", "write_results"]

LABELS = {"ucb1": "UCB1", "ucbt": "UCBT", "egreedy": "e-greedy", "edecr": "e-decr.",
          "egreedy_reg": "e-greedy reg.", "edecr_reg": "e-decr. reg."}
_BASE = ("ucb1", "ucbt", "egreedy", "edecr")
_REG = ("egreedy_reg", "edecr_reg")

Key = tuple[str, bool, str]


def _key(r: CellResult) -> Key:
    return (r.cell.simulator.name, r.cell.config.forced_pulls > 1, r.cell.name)


def _table(results: Sequence[CellResult]) -> dict[Key, CellResult]:
    return {_key(r): r for r in results}


def results_json(results: Sequence[CellResult], runs: int, seed: int) -> dict[str, Any]:
    table = _table(results)
    cells = []
    for sim in SIMULATORS:
        for forced in (False, True):
            for s in STRATEGIES:
                r = table[(sim, forced, s)]
                cells.append({"simulator": sim, "forced": forced, "strategy": s, "overall": r.overall,
                              "overall_se": r.overall_se, "last7": r.last7, "last7_se": r.last7_se})
    return {"runs": runs, "seed": seed, "horizon": results[0].cell.simulator.horizon, "cells": cells}


def write_results(path: Path, results: Sequence[CellResult], runs: int, seed: int) -> None:
    path.write_text(json.dumps(results_json(results, runs, seed), indent=2) + "\n")


def gap(ours: float, se: float, paper: float, runs: int) -> float:
    """|ours - paper| in combined standard errors, the paper's SE taken as ours at 1M runs."""
    se_paper = se * math.sqrt(runs / PAPER_RUNS)
    return abs(ours - paper) / math.hypot(se, se_paper)


@dataclass(frozen=True)
class Verdict:
    claim: str
    holds: bool
    detail: str


def _z(a: CellResult, b: CellResult, attr: str = "overall") -> float:
    """(a - b) over the independent-samples SE; common random numbers make the true SE smaller."""
    se = math.hypot(getattr(a, attr + "_se"), getattr(b, attr + "_se"))
    return (getattr(a, attr) - getattr(b, attr)) / se


def _ranking(results: dict[Key, CellResult], sim: str, forced: bool) -> list[str]:
    """The six strategies from best to worst overall."""
    return sorted(STRATEGIES, key=lambda s: -results[(sim, forced, s)].overall)


def _overtake_day(results: dict[Key, CellResult], sim: str) -> int | None:
    """First day from which both regression variants beat all four others every day (no forced)."""
    reg = [results[(sim, False, s)].daily for s in _REG]
    base = [results[(sim, False, s)].daily for s in _BASE]
    h = reg[0].size
    lead = [min(r[t] for r in reg) > max(b[t] for b in base) for t in range(h)]
    for d in range(h):
        if all(lead[d:]):
            return d + 1
    return None


def verdicts(results: Sequence[CellResult], extra: Sequence[CellResult] = ()) -> list[Verdict]:
    t = _table(results)
    out: list[Verdict] = []
    for sim in SIMULATORS:
        rows = []
        ok = True
        for forced in (False, True):
            for attr in ("overall", "last7"):
                worst_reg = min((t[(sim, forced, s)] for s in _REG), key=lambda r: getattr(r, attr))
                best_base = max((t[(sim, forced, s)] for s in _BASE), key=lambda r: getattr(r, attr))
                z = _z(worst_reg, best_base, attr)
                ok &= z > 0
                rows.append(f"{'forced' if forced else 'no forced'} {attr}: worst reg. ({worst_reg.cell.name}) "
                            f"- best other ({best_base.cell.name}) = "
                            f"{getattr(worst_reg, attr) - getattr(best_base, attr):+.1f} ({z:+.1f} SE)")
        out.append(Verdict(f"Regression variants beat the other four strategies ({sim} simulator)", ok,
                           "; ".join(rows)))
    for sim in SIMULATORS:
        for forced, expect in ((False, "egreedy_reg"), (True, "edecr_reg")):
            best = max((t[(sim, forced, s)] for s in STRATEGIES), key=lambda r: r.overall)
            runner = max((t[(sim, forced, s)] for s in STRATEGIES if s != best.cell.name), key=lambda r: r.overall)
            out.append(Verdict(
                f"Best overall ({sim}, {'forced' if forced else 'no forced'}) is {LABELS[expect]} (bold in the paper)",
                best.cell.name == expect,
                f"best: {best.cell.name} {best.overall:.1f}, next: {runner.cell.name} {runner.overall:.1f} "
                f"({_z(best, runner):+.1f} SE)"))
    up, flat, n = 0, 0, 0
    lines = []
    for sim in SIMULATORS:
        for s in STRATEGIES:
            no, yes = t[(sim, False, s)], t[(sim, True, s)]
            n += 1
            up += yes.last7 > no.last7
            flat += _z(yes, no) < 2.0
            lines.append(f"{sim}/{s}: last7 {yes.last7 - no.last7:+.1f}, overall {yes.overall - no.overall:+.1f}")
    out.append(Verdict("Forced exploration raises last-7 rewards (generally)", up >= n - 2,
                       f"last-7 higher with forcing in {up}/{n} cells. " + "; ".join(lines)))
    out.append(Verdict("Forced exploration does not raise the overall mean (lower or even)", flat >= n - 2,
                       f"overall not significantly higher (< +2 SE) in {flat}/{n} cells"))
    for sim in SIMULATORS:
        order = {f: _ranking(t, sim, f) for f in (False, True)}
        out.append(Verdict(f"Forced exploration leaves the overall order of the six strategies unchanged ({sim})",
                           order[False] == order[True],
                           f"no forced: {' > '.join(order[False])}; forced: {' > '.join(order[True])}"))
    for sim in SIMULATORS:
        day = _overtake_day(t, sim)
        out.append(Verdict(f"Regression variants overtake the other four by about day 10 and stay ahead ({sim}, no forced)",
                           day is not None and day <= 15,
                           f"from day {day} on both regression variants lead every day" if day else "they never lead for good"))
    ucb = {r.cell.name: r for r in extra}
    tuned, poor = (ucb.get(f"ucb1_c{c:g}") for c in FIG5_C)
    ucbt = t[("stationary", False, "ucbt")]
    if tuned is not None and poor is not None:
        out.append(Verdict(f"UCBT beats UCB1 with a poorly tuned C = {FIG5_C[1]:g} (stationary)", _z(ucbt, poor) > 2,
                           f"overall {ucbt.overall:.1f} vs {poor.overall:.1f} ({_z(ucbt, poor):+.1f} SE); "
                           f"last 7 {ucbt.last7:.1f} vs {poor.last7:.1f}"))
        closing = (tuned.overall - ucbt.overall, tuned.last7 - ucbt.last7)
        out.append(Verdict(
            f"UCBT approaches tuned UCB1 (C = {FIG5_C[0]:g}): its gap shrinks from overall to the last 7 days",
            closing[1] < closing[0],
            f"UCB1 - UCBT: overall {closing[0]:+.1f} ({_z(tuned, ucbt):+.1f} SE), "
            f"last 7 {closing[1]:+.1f} ({_z(tuned, ucbt, 'last7'):+.1f} SE)"))
    return out


def write_report(
    path: Path,
    results: Sequence[CellResult],
    extra: Sequence[CellResult],
    runs: int,
    seed: int,
    settings: dict[str, Any],
    figures: Sequence[str],
) -> None:
    t = _table(results)
    lines = [
        "# Reproduction of Tables 3 and 4",
        "",
        f"Runs per cell: {runs:,}; seed {seed}; horizon {results[0].cell.simulator.horizon}. Settings: "
        + ", ".join(f"{k} = {v}" for k, v in settings.items()) + ".",
        "",
        "Each entry: ours (standard error) / paper / gap. The gap is |ours - paper| / sqrt(se_ours^2 +",
        "se_paper^2); the paper prints no standard errors, so se_paper is **estimated** as our SE scaled",
        f"to the paper's {PAPER_RUNS:,} runs (se_ours * sqrt({runs:,} / {PAPER_RUNS:,})).",
        "",
    ]
    worst: list[tuple[float, str]] = []
    for num, sim in ((3, "stationary"), (4, "pattern")):
        lines += [f"## Table {num}: {sim} step simulator", "",
                  "| strategy | no forced: overall | no forced: last 7 | forced: overall | forced: last 7 |",
                  "| --- | --- | --- | --- | --- |"]
        for s in STRATEGIES:
            cols = []
            for forced in (False, True):
                r = t[(sim, forced, s)]
                p_overall, p_last = TABLE3_4[(sim, forced, s)]
                for ours, se, paper, what in ((r.overall, r.overall_se, p_overall, "overall"),
                                              (r.last7, r.last7_se, p_last, "last 7")):
                    g = gap(ours, se, paper, runs)
                    worst.append((g, f"{sim} {'forced' if forced else 'no forced'} {s} {what}: "
                                     f"{ours - paper:+.1f}"))
                    cols.append(f"{ours:.1f} ({se:.1f}) / {paper:.1f} / {g:.1f}")
            lines.append(f"| {LABELS[s]} | " + " | ".join(cols) + " |")
        lines.append("")
    within = sum(g <= 2 for g, _ in worst)
    lines += [f"Entries within 2 combined SE of the paper: {within} of {len(worst)}. Largest gaps:", ""]
    lines += [f"- {d} ({g:.1f} SE)" for g, d in sorted(worst, reverse=True)[:8]]
    if extra:
        lines += ["", "## Fig. 5 cells (stationary, no forced exploration)", "",
                  "| strategy | overall | last 7 |", "| --- | --- | --- |"]
        for r in [t[("stationary", False, "ucbt")], *extra]:
            lines.append(f"| {r.cell.name} | {r.overall:.1f} ({r.overall_se:.1f}) | {r.last7:.1f} ({r.last7_se:.1f}) |")
    lines += ["", "## The paper's claims, checked on our numbers", "",
              "z values use the independent-samples SE; all cells share their simulator's streams (common",
              "random numbers), so the true SE of a difference is smaller and these z are conservative.", ""]
    for v in verdicts(results, extra):
        lines.append(f"- **{'holds' if v.holds else 'does not hold'}**: {v.claim}. {v.detail}.")
    if figures:
        lines += ["", "## Figures", ""] + [f"- ![{f}]({f})" for f in figures]
    path.write_text("\n".join(lines) + "\n")
