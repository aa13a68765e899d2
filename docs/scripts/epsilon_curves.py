"""Overall / last 7 of the stationary epsilon cells as a function of epsilon (docs/reproduction.md).

The engine and core unchanged, 200,000 runs, seed 0. A record of a diagnostic, not part of the engine.
Usage, from the repository root: nice -n 19 .venv/bin/python docs/scripts/epsilon_curves.py OUT.json
"""

import json
import math
import sys

from sim.engine import run
from sim.experiments import cell, simulator
from sim.paper import TABLE3_4

GRID = {
    "egreedy": (0.03, 0.05, 0.08, 0.11, 0.15, 0.2, 0.25, 0.3),
    "edecr": (0.3, 0.5, 0.6, 0.7, 0.85, 1.0, 1.2),
}
sim = simulator("stationary")
cells = [
    cell(s, sim, f, param=v, name=f"{s}|{f}|{v}") for s, vs in GRID.items() for f in (False, True) for v in vs
]
res = run(cells, 0, 200_000, workers=2, progress=False)
out = []
for r in res:
    s, f, v = r.cell.name.split("|")
    po, pl = TABLE3_4[("stationary", f == "True", s)]
    k = math.sqrt(1 + r.runs / 1e6)
    out.append(
        dict(
            strategy=s,
            forced=f == "True",
            eps=float(v),
            overall=r.overall,
            overall_se=r.overall_se,
            last7=r.last7,
            last7_se=r.last7_se,
        )
    )
    print(
        f"{s:8} forced={f:5} eps={v:5}  overall {r.overall:7.1f} ({r.overall_se:.1f}) gap {r.overall - po:+6.1f} "
        f"[{(r.overall - po) / (r.overall_se * k):+5.1f}]  last7 {r.last7:7.1f} ({r.last7_se:.1f}) gap {r.last7 - pl:+6.1f} "
        f"[{(r.last7 - pl) / (r.last7_se * k):+5.1f}]",
        flush=True,
    )
with open(sys.argv[1], "w") as fh:
    json.dump(out, fh, indent=1)
