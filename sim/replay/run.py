"""A whole replay: some cells, N virtual players each, with checks, into a results document.

``run_replay`` replays the cells one after another through one client (its concurrency bounds the
requests in flight), compares each fault-free cell with the in-process engine decision by
decision (arm, propensity, every arm's probability, reason, reward), recomputes every decision
with the core from what the service knew (also with faults), and returns the results document (the shape of ``sim reproduce``'s, plus equivalence, fault,
latency and throughput sections). Any difference is collected into ``failures``; the caller
decides how loudly to fail (the CLI exits non-zero).
"""

from __future__ import annotations

import datetime as dt
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm import tqdm

from sim.engine import Cell
from sim.replay.checks import core_check, summarize
from sim.replay.client import StrideClient
from sim.replay.equivalence import Equivalence, compare_with_engine
from sim.replay.faults import Faults
from sim.replay.runner import (
    DEFAULT_START,
    CellReplay,
    ReplayCheckError,
    cell_label,
    is_forced,
    replay_cell,
)

__all__ = ["run_replay"]


def _horizon(cells: Sequence[Cell]) -> int:
    horizons = {c.simulator.horizon for c in cells}
    if len(horizons) != 1:
        raise ValueError("all cells must share one horizon")
    return horizons.pop()


@dataclass
class _Tally:
    """What the cells' replays add up to: failures, the core and engine checks, the faults."""

    compare: bool
    failures: list[str] = field(default_factory=list)
    engine_eq: Equivalence = field(default_factory=Equivalence)
    core_total: int = 0
    core_bad: int = 0
    fault_checks: dict[str, int] = field(default_factory=dict)
    fault_counts: dict[str, int] = field(default_factory=dict)

    def add(self, result: CellReplay, row: dict[str, Any]) -> None:
        row.update(summarize(result.rewards_by_calendar_day()))
        row["experiment_id"] = result.experiment_id
        row["decisions"] = result.decisions
        if result.cell.field is not None:  # the field mode: each decision on its own basis
            from sim.replay.field import field_core_check

            total, bad = field_core_check(result)
        else:
            total, bad = core_check(result)
        self.core_total += total
        self.core_bad += len(bad)
        self.failures += [f"core recomputation differs: {b}" for b in bad[:10]]
        for k, v in result.checks.items():
            self.fault_checks[k] = self.fault_checks.get(k, 0) + v
        for k, v in result.faults.items():
            self.fault_counts[k] = self.fault_counts.get(k, 0) + v
        if self.compare:
            eq = compare_with_engine(result)
            row["equivalence"] = eq.as_dict()
            self.engine_eq.add(eq)
            self.failures += [f"engine differs: {d}" for d in eq.details]


def _document(tally: _Tally, rows: list[dict[str, Any]], perf: dict[str, Any], faults: Faults, *,
              n_players: int, seed: int, horizon: int, start: dt.date, enroll_days: int = 1) -> dict[str, Any]:
    engine_eq, failures = tally.engine_eq, tally.failures
    doc: dict[str, Any] = {
        "runs": n_players,
        "seed": seed,
        "horizon": horizon,
        "start_date": start.isoformat(),
        "enroll_days": enroll_days,
        "cells": rows,
        "equivalence": engine_eq.as_dict() if tally.compare else None,
        "core_check": {"decisions": tally.core_total, "mismatches": tally.core_bad},
        "faults": {
            "rates": {k: getattr(faults, k) for k in ("skip", "drop", "late", "retry", "duplicate")},
            "planned": tally.fault_counts,
            "exercised": tally.fault_checks,
        },
        "requests": perf["requests"],
        "elapsed_s": perf["elapsed_s"],
        "throughput_rps": perf["throughput_rps"],
        "latency_ms": perf["latency_ms"],
        "retries": perf["retries"],
        "operations": perf["operations"],
        "failures": failures,
    }
    if tally.compare and not engine_eq.ok:
        failures.insert(0, f"engine equivalence failed: {engine_eq.as_dict()}")
    return doc


async def run_replay(
    client: StrideClient,
    cells: Sequence[Cell],
    *,
    n_players: int,
    seed: int,
    faults: Faults | None = None,
    start: dt.date = DEFAULT_START,
    progress: bool | None = None,
    equivalence: bool = True,
    enroll_days: int = 1,
) -> dict[str, Any]:
    """Replay ``cells`` and return the results document; ``failures`` lists every defect found.
    ``enroll_days`` > 1: each cell's players enroll over that many days (pooling cells)."""
    if n_players < 1 or not cells:
        raise ValueError("need at least one player and one cell")
    faults = faults or Faults()
    horizon = _horizon(cells)
    if progress is None:
        progress = sys.stderr.isatty()
    bar = tqdm(total=len(cells) * horizon * n_players, unit="player-day", unit_scale=True, file=sys.stderr,
               disable=not progress, desc="replay")
    rows: list[dict[str, Any]] = []
    tally = _Tally(compare=equivalence and not faults.changes_decisions)
    started = time.perf_counter()
    client.recorder.started = started
    try:
        for cell in cells:
            bar.set_postfix_str(cell_label(cell))
            row: dict[str, Any] = {
                "simulator": cell.simulator.name, "forced": is_forced(cell), "strategy": cell.name,
                "config": cell.config.model_dump(mode="json"),
            }
            try:
                result = await replay_cell(client, cell, n_players=n_players, seed=seed, faults=faults,
                                           start=start, progress=bar.update, enroll_days=enroll_days)
            except ReplayCheckError as exc:
                tally.failures.append(str(exc))
                rows.append({**row, "error": str(exc).splitlines()[0]})
                continue
            tally.add(result, row)
            rows.append(row)
    finally:
        bar.close()
    perf = client.recorder.summary(time.perf_counter() - started)
    return _document(tally, rows, perf, faults, n_players=n_players, seed=seed, horizon=horizon, start=start,
                     enroll_days=enroll_days)
