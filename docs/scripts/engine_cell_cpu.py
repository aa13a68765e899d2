"""The engine's CPU per decision, cell by cell, in one process.

``PYTHONPATH=<checkout> python docs/scripts/engine_cell_cpu.py ucb1,ucbt,thompson [--repeat 3]``

Plays one chunk (the engine's shared streams and day loop, ``sim.engine.play``; 4,096 stationary runs x 70 days, no forced exploration) of each named cell
(``sim.experiments.cell``), after one warm-up chunk each, ``--repeat`` times in turn, and prints
one JSON line: million decisions per CPU-second (process time), the median over the repeats.
Run it from two checkouts alternately to compare code versions on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from sim.engine import Cell, play, shared_streams
from sim.experiments import cell, simulator

RUNS, DAYS = 4096, 70


def chunk(c: Cell) -> None:
    """What the engine does for one chunk of one cell: the shared streams, then the day loop."""
    shared = shared_streams([c], 1, np.arange(RUNS, dtype=np.int64))
    for _ in play(c, shared):
        pass


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("strategies", help="comma-separated cell names, e.g. ucb1,thompson_reg")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    names = args.strategies.split(",")
    cells = {n: cell(n, simulator("stationary"), False) for n in names}
    for c in cells.values():
        chunk(c)  # warm-up: tables, caches
    times: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(args.repeat):
        for n, c in cells.items():
            t0 = time.process_time()
            chunk(c)
            times[n].append(time.process_time() - t0)
    print(json.dumps({n: RUNS * DAYS / statistics.median(v) / 1e6 for n, v in times.items()}))


if __name__ == "__main__":
    main()
