"""DR candidates on the `python -m sim ope` logs: the direct model's safeguards x the DR coefficient variants.

For one simulator and logging policy, R repeats x N players are logged as `python -m sim ope` logs
them (same engine, seed 13, repeats, truth); each target is evaluated with every direct-model
variant (`target_view`'s ``clip`` and ``rows_per_coef``; a mean-oracle target only once, the
safeguards do not change it) and every DR variant (`summarise(..., dr=...)`: "classic" b = (1, 0),
"model" b_1 only, "model+weight" b_1 and b_2). One line per target and model: per estimator
bias / RMSE (RMSE over IPS's) / coverage, mean SE ~ spread.

    python docs/scripts/ope_dr_candidates.py SIMULATOR LOGGING TARGETS PLAYERS REPEATS [MODELS]
    python docs/scripts/ope_dr_candidates.py pattern ucbt_floored egreedy_reg,thompson 1000 40 clip+gate2,clip+gate3,clip,gate2

LOGGING: egreedy_reg | ucbt_floored (docs/evaluation.md's two logging policies); TARGETS: paper
strategy names or thompson / thompson_reg, comma-separated; MODELS (default all): raw, clip,
gate2, gate3, clip+gate2, clip+gate3.
"""

import math
import sys
import time

import numpy as np

from app.bandit.ope import player_sums, summarise, target_view
from sim.experiments import simulator
from sim.ope import concat_sums, parse_config, simulated_log

LOGGING = {"egreedy_reg": '{"name": "egreedy_reg 0.11", "strategy": {"kind": "egreedy", "epsilon": 0.11}, "oracle": {"kind": "regression", "lags": 7}}',
           "ucbt_floored": '{"name": "ucbt f=0.05", "strategy": {"kind": "ucbt"}, "min_propensity": 0.05}'}
TARGETS = {"thompson": '{"name": "thompson", "strategy": {"kind": "thompson"}}',
           "thompson_reg": '{"name": "thompson_reg", "strategy": {"kind": "thompson"}, "oracle": {"kind": "regression", "lags": 7}}'}
MODELS = {"raw": dict(clip=False, rows_per_coef=0.0), "clip": dict(clip=True, rows_per_coef=0.0),
          "gate2": dict(clip=False, rows_per_coef=2.0), "gate3": dict(clip=False, rows_per_coef=3.0),
          "clip+gate2": dict(clip=True, rows_per_coef=2.0), "clip+gate3": dict(clip=True, rows_per_coef=3.0)}
KINDS = ("classic", "model", "model+weight")

simname, logname, targets, players, repeats = sys.argv[1], sys.argv[2], sys.argv[3].split(","), int(sys.argv[4]), int(sys.argv[5])
models = sys.argv[6].split(",") if len(sys.argv) > 6 else list(MODELS)
sim = simulator(simname, integer=True)
_, logging = parse_config(LOGGING[logname], sim)
tcfg = {t: parse_config(TARGETS.get(t, t), sim)[1] for t in targets}
seed = 13
total = players * repeats
per_chunk = max(1, 8192 // players) * players
sums = {(t, m): [] for t in targets for m in models}
truth = {t: [] for t in targets}
t0 = time.process_time()
for first in range(0, total, per_chunk):
    ids = np.arange(first, min(first + per_chunk, total), dtype=np.int64)
    log, mu = simulated_log(sim, logging, seed, ids)
    fallback = np.repeat(log.rewards.mean(axis=1).reshape(-1, players).mean(axis=1), players)
    for t in targets:
        for m in (models if tcfg[t].oracle.kind == "regression" else models[:1]):
            view = target_view(tcfg[t], log, fallback, **MODELS[m])
            sums[(t, m)].append(player_sums(log, view))
        truth[t].append(((view.probabilities * mu).sum(axis=2) * log.used).sum(axis=1))
print(f"# {simname} {logname} {players}x{repeats} cpu {time.process_time()-t0:.0f}s", flush=True)
for t in targets:
    tr = np.concatenate(truth[t])
    for m in (models if tcfg[t].oracle.kind == "regression" else models[:1]):
        s = concat_sums(sums[(t, m)])
        pop = tr.sum() / s.decisions.sum()
        res = {}
        for name in ("ips", "snips", *KINDS):
            est, cov, ses = [], [], []
            for r in range(repeats):
                sl = slice(r * players, (r + 1) * players)
                ev = summarise(s.take(sl), dr=name if name in KINDS else "classic")
                x = getattr(ev, name if name in ("ips", "snips") else "dr")
                if x is None:
                    break
                est.append(x.estimate)
                ses.append(x.se)
                cov.append(x.ci95[0] <= pop <= x.ci95[1])
            if not est:
                res[name] = None
                continue
            est = np.array(est)
            res[name] = (est.mean() - pop, math.sqrt(np.mean((est - pop) ** 2)), np.mean(cov), np.mean(ses), est.std(ddof=1))
        if res["ips"] is None:
            print(f"{t:14s} {m:11s} not identifiable")
            continue
        ips = res["ips"][1]
        line = f"{t:14s} {m:11s} " + "  ".join(f"{n}: {v[0]:+.1f}/{v[1]:.1f}({v[1]/ips:.3f})/{v[2]:.3f} se{v[3]:.0f}~sd{v[4]:.0f}" for n, v in res.items())
        print(line, flush=True)
