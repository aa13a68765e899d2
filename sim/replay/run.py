"""A whole replay: some cells, N virtual players each, with checks, into a results document.

``run_replay`` replays the cells one after another through one client (its concurrency bounds the
requests in flight), compares each fault-free cell with the in-process engine decision by
decision (arm, propensity, every arm's probability, reason, reward), recomputes every decision with the core from what the service knew (also with faults),
and returns the results document (the shape of ``sim reproduce``'s, plus equivalence, fault,
latency and throughput sections). Any difference is collected into ``failures``; the caller
decides how loudly to fail (the CLI exits non-zero).
"""

from __future__ import annotations

import datetime as dt
import sys
import time
from collections.abc import Sequence
from typing import Any

from tqdm import tqdm

from sim.engine import Cell
from sim.replay.client import StrideClient
from sim.replay.equivalence import Equivalence, compare_with_engine
from sim.replay.faults import Faults
from sim.replay.runner import (
    DEFAULT_START,
    ReplayCheckError,
    cell_label,
    core_check,
    is_forced,
    replay_cell,
    summarize,
)

__all__ = ["run_replay"]


def _horizon(cells: Sequence[Cell]) -> int:
    horizons = {c.simulator.horizon for c in cells}
    if len(horizons) != 1:
        raise ValueError("all cells must share one horizon")
    return horizons.pop()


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
) -> dict[str, Any]:
    """Replay ``cells`` and return the results document; ``failures`` lists every defect found."""
    if n_players < 1 or not cells:
        raise ValueError("need at least one player and one cell")
    faults = faults or Faults()
    horizon = _horizon(cells)
    if progress is None:
        progress = sys.stderr.isatty()
    bar = tqdm(total=len(cells) * horizon * n_players, unit="player-day", unit_scale=True, file=sys.stderr,
               disable=not progress, desc="replay")
    rows: list[dict[str, Any]] = []
    failures: list[str] = []
    engine_eq = Equivalence()
    core_total = core_bad = 0
    fault_checks: dict[str, int] = {}
    fault_counts: dict[str, int] = {}
    compare = equivalence and not faults.changes_decisions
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
                                           start=start, progress=bar.update)
            except ReplayCheckError as exc:
                failures.append(str(exc))
                rows.append({**row, "error": str(exc).splitlines()[0]})
                continue
            row.update(summarize(result.rewards_by_calendar_day()))
            row["experiment_id"] = result.experiment_id
            row["decisions"] = result.decisions
            total, bad = core_check(result)
            core_total += total
            core_bad += len(bad)
            failures += [f"core recomputation differs: {b}" for b in bad[:10]]
            for k, v in result.checks.items():
                fault_checks[k] = fault_checks.get(k, 0) + v
            for k, v in result.faults.items():
                fault_counts[k] = fault_counts.get(k, 0) + v
            if compare:
                eq = compare_with_engine(result)
                row["equivalence"] = eq.as_dict()
                engine_eq.add(eq)
                failures += [f"engine differs: {d}" for d in eq.details]
            rows.append(row)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    perf = client.recorder.summary(elapsed)
    doc: dict[str, Any] = {
        "runs": n_players,
        "seed": seed,
        "horizon": horizon,
        "start_date": start.isoformat(),
        "cells": rows,
        "equivalence": engine_eq.as_dict() if compare else None,
        "core_check": {"decisions": core_total, "mismatches": core_bad},
        "faults": {
            "rates": {k: getattr(faults, k) for k in ("skip", "drop", "late", "retry", "duplicate")},
            "planned": fault_counts,
            "exercised": fault_checks,
        },
        "requests": perf["requests"],
        "elapsed_s": perf["elapsed_s"],
        "throughput_rps": perf["throughput_rps"],
        "latency_ms": perf["latency_ms"],
        "retries": perf["retries"],
        "operations": perf["operations"],
        "failures": failures,
    }
    if compare and not engine_eq.ok:
        failures.insert(0, f"engine equivalence failed: {engine_eq.as_dict()}")
    return doc
