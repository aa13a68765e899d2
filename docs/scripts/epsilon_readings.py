"""Alternative readings of the stationary epsilon-greedy / epsilon-decreasing cells (docs/reproduction.md).

A record of a measurement, not part of the engine: a re-implementation of the mean-oracle epsilon
decision rule with a switch per reading, checked bit for bit against the engine (``sim.engine.play``)
on the default reading before anything is measured. Every variant plays the same runs on the same
base-step, adjustment and decision streams as the engine (common random numbers), so each variant's
difference from the default comes with a paired standard error.

Usage, from the repository root:
    nice -n 19 .venv/bin/python docs/scripts/epsilon_readings.py RUNS SEED OUT.json [VARIANT,VARIANT]
(docs/reproduction.md: RUNS = 200000, SEED = 0.) The optional list restricts the variants measured.
"""

import json
import math
import sys
import time

import numpy as np

from app.bandit import Policy
from sim.engine import play as engine_play
from sim.engine import shared_streams
from sim.experiments import cell, simulator
from sim.simulators import ARM_HIGH, ARM_LOW, BLOCK, Simulator

RUNS = int(sys.argv[1])
SEED = int(sys.argv[2])
OUT = sys.argv[3]
ONLY = sys.argv[4].split(",") if len(sys.argv) > 4 else None
CHUNK = 4 * BLOCK
K = 3
EPS = {"egreedy": 0.11, "edecr": 0.7}


def play(
    steps,
    adjust,
    uc,
    up,
    strat,
    forced,
    *,
    tie="random",
    t_mode="day",
    coin_in_forced=False,
    update_explore=True,
    explore_others=False,
    fixed_u=None,
    stats=None,
    greedy_by="mean",
    zero_init=False,
):
    h, n = steps.shape
    cnt = np.zeros((n, K))
    tot = np.zeros((n, K))
    out = np.empty((h, n))
    rows = np.arange(n)
    forced_end = np.zeros(n)  # last forced day per run
    for t in range(1, h + 1):
        c, p = uc[t - 1], up[t - 1]
        quota = np.maximum((0 if zero_init else forced) - cnt, 0)
        qt = quota.sum(1)
        in_forced = qt > 0
        target = p * qt
        forced_arm = (quota[:, 0] <= target).astype(int) + (quota[:, 0] + quota[:, 1] <= target)
        mean = np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0 if zero_init else np.inf)
        if greedy_by == "sum":
            mean = np.where(cnt > 0, tot, np.inf)
        top = mean.max(1)
        best = mean == top[:, None]
        nb = best.sum(1)
        if tie == "random":
            j = np.minimum((p * nb).astype(int), nb - 1)  # j-th maximiser
            greedy = np.argmax(np.cumsum(best, 1) > j[:, None], 1)
        elif tie == "first":
            greedy = np.argmax(best, 1)
        else:
            greedy = K - 1 - np.argmax(best[:, ::-1], 1)
        if stats is not None and t > 3 * forced:
            stats["ties"] = stats.get("ties", 0) + int((nb > 1).sum())
        if strat == "egreedy":
            e = np.full(n, EPS[strat])
        else:
            if t_mode == "day":
                tt = np.full(n, float(t))
            elif t_mode == "pulls":  # completed pulls before today
                tt = np.full(n, float(t - 1))
            elif t_mode == "policy":  # 1-based day of the strategy's own policy
                tt = t - forced_end
            tt = np.maximum(tt, 1e-300)
            e = np.minimum(1.0, 1.0 / tt ** EPS[strat])
        explore = c < e
        if explore_others:
            o = np.minimum((p * (K - 1)).astype(int), K - 2)
            uniform = o + (o >= greedy)
        else:
            uniform = np.minimum((p * K).astype(int), K - 1)
        arm = np.where(explore, uniform, greedy)
        if coin_in_forced:
            arm = np.where(in_forced & ~explore, forced_arm, arm)
        else:
            arm = np.where(in_forced, forced_arm, arm)
        u = adjust[t - 1] if fixed_u is None else fixed_u[arm, rows]
        low = ARM_LOW[arm]
        r = np.rint(steps[t - 1] * (1.0 + low + (ARM_HIGH[arm] - low) * u))
        out[t - 1] = r
        upd = np.ones(n, bool) if update_explore else (in_forced | ~explore)
        hit = (arm[:, None] == np.arange(K)) & upd[:, None]
        cnt += hit
        tot += np.where(hit, r[:, None], 0.0)
        quota2 = np.maximum(forced - cnt, 0).sum(1)
        forced_end = np.where(in_forced & (quota2 == 0), t, forced_end)
    return out


def play_core(cfg_cell, steps, adjust, uc, up, fixed_u=None):
    pol = Policy(cfg_cell.config)
    h, n = steps.shape
    st = pol.init(n)
    out = np.empty((h, n))
    rows = np.arange(n)
    for t in range(1, h + 1):
        d = pol.decide(st, t, uc[t - 1], up[t - 1])
        u = adjust[t - 1] if fixed_u is None else fixed_u[d.arms, rows]
        low = ARM_LOW[d.arms]
        r = np.rint(steps[t - 1] * (1.0 + low + (ARM_HIGH[d.arms] - low) * u))
        st = pol.update(st, d.arms, r)
        out[t - 1] = r
    return out


def summarize(rew, skip=0):
    r = rew[skip:]
    return r.mean(0), r[-7:].mean(0)


VARIANTS = []  # (name, cell key, kind, kwargs)
for strat in ("egreedy", "edecr"):
    for f in (1, 4):
        key = f"{strat}/{'forced' if f == 4 else 'nf'}"
        VARIANTS += [
            (key, "default", dict()),
            (key, "pcg_uniforms", dict(rng="pcg")),
            (key, "swap_coin_pick", dict(rng="swap")),
            (key, "tie_first", dict(tie="first")),
            (key, "tie_last", dict(tie="last")),
            (key, "coin_in_forced", dict(coin_in_forced=True)),
            (key, "no_update_on_explore", dict(update_explore=False)),
            (key, "forced_outside_horizon", dict(outside=True)),
            (key, "fixed_r_per_run", dict(fixed=True)),
        ]
        if strat == "edecr":
            VARIANTS += [(key, "t_pulls", dict(t_mode="pulls")), (key, "t_policy", dict(t_mode="policy"))]
        if f == 4:
            VARIANTS += [(key, "forced_5", dict(forced=5))]
        VARIANTS += [(key, "greedy_by_sum", dict(greedy_by="sum"))]
        if f == 1:
            VARIANTS += [(key, "zero_init_no_forced", dict(zero_init=True))]
VARIANTS += [
    ("ucb1/nf", "default", dict(core=True)),
    ("ucb1/nf", "fixed_r_per_run", dict(core=True, fixed=True)),
    ("ucb1/nf", "forced_outside_horizon", dict(core=True, outside=True)),
    ("ucb1/forced", "default", dict(core=True)),
    ("ucb1/forced", "forced_outside_horizon", dict(core=True, outside=True)),
]
if ONLY:
    VARIANTS = [v for v in VARIANTS if v[1] in ONLY or v[1] == "default"]

acc = {}  # (key, name) -> [overall list, last7 list, base-paired diff lists]
sim70 = simulator("stationary")
t0 = time.time()
for first in range(0, RUNS, CHUNK):
    n = min(CHUNK, RUNS - first)
    ids = np.arange(first, first + n)
    sh = shared_streams([cell("egreedy", sim70, False)], SEED, ids)
    steps, adjust = sh.streams[sim70]
    prng = np.random.default_rng(np.random.SeedSequence([SEED, 777, first]))
    pc, pp = prng.random(sh.u_coin.shape), prng.random(sh.u_coin.shape)
    fixed_u = np.random.default_rng(np.random.SeedSequence([SEED, 778, first])).random((K, n))
    long_cache = {}
    if first == 0:  # check the re-implementation against the engine, bit for bit
        for strat in ("egreedy", "edecr"):
            for forced in (False, True):
                c = cell(strat, sim70, forced)
                eng = np.stack([r for _, r in engine_play(c, sh)])
                mine = play(steps, adjust, sh.u_coin, sh.u_pick, strat, 4 if forced else 1)
                assert np.array_equal(eng, mine), (strat, forced)
        print("re-implementation == engine on the first chunk", flush=True)
    for key, name, kw in VARIANTS:
        strat, fl = key.split("/")
        forced = 4 if fl == "forced" else 1
        forced = kw.get("forced", forced)
        uc, up = sh.u_coin, sh.u_pick
        if kw.get("rng") == "pcg":
            uc, up = pc, pp
        elif kw.get("rng") == "swap":
            uc, up = sh.u_pick, sh.u_coin
        st, ad = steps, adjust
        skip = 0
        base_key = (key, "default")
        if kw.get("outside"):
            # forced days outside the 70: play 70 + 3*forced days on longer streams, average the last 70
            hh = 70 + 3 * forced
            if hh not in long_cache:
                s2 = Simulator("stationary", horizon=hh)
                sh2 = shared_streams([cell("egreedy", s2, False)], SEED, ids)
                long_cache[hh] = (sh2.streams[s2], sh2.u_coin, sh2.u_pick)
            (st, ad), uc, up = long_cache[hh]
            skip = 3 * forced
        fx = fixed_u if kw.get("fixed") else None
        if kw.get("core"):
            rew = play_core(cell(strat, sim70, fl == "forced"), st, ad, uc, up, fixed_u=fx)
        else:
            extra = {
                k: v
                for k, v in kw.items()
                if k
                in (
                    "tie",
                    "t_mode",
                    "coin_in_forced",
                    "update_explore",
                    "explore_others",
                    "greedy_by",
                    "zero_init",
                )
            }
            stats = {}
            rew = play(st, ad, uc, up, strat, forced, fixed_u=fx, stats=stats, **extra)
            if name.startswith("tie") or name == "default":
                acc.setdefault((key, name + "#ties"), [0])[0] += stats.get("ties", 0)
        o, last7 = summarize(rew, skip)
        if kw.get("outside"):  # paired baseline on the same long streams: the default, first 70 days
            if kw.get("core"):
                b = play_core(
                    cell(strat, Simulator("stationary", horizon=st.shape[0]), fl == "forced"),
                    st[:70],
                    ad[:70],
                    uc[:70],
                    up[:70],
                )
            else:
                b = play(st[:70], ad[:70], uc[:70], up[:70], strat, forced)
            bo, bl = summarize(b)
            acc.setdefault((key, name + "#base"), [[], []])
            acc[(key, name + "#base")][0].append(bo)
            acc[(key, name + "#base")][1].append(bl)
        a = acc.setdefault((key, name), [[], []])
        a[0].append(o)
        a[1].append(last7)
    print(f"{first + n} runs, {time.time() - t0:.0f} s", flush=True)

PAPER = {
    "egreedy/nf": (8919.6, 9001.9),
    "edecr/nf": (8930.1, 9022.0),
    "egreedy/forced": (8947.0, 9064.1),
    "edecr/forced": (8956.7, 9083.2),
    "ucb1/nf": (8989.7, 9114.5),
    "ucb1/forced": (8982.8, 9129.6),
}
res = {}
for (key, name), v in acc.items():
    if name.endswith("#ties"):
        res[f"{key} {name}"] = v[0]
        continue
    if name.endswith("#base"):
        continue
    o = np.concatenate(v[0])
    last7 = np.concatenate(v[1])
    bv = acc[(key, name + "#base")] if name == "forced_outside_horizon" else acc[(key, "default")]
    bo = np.concatenate(bv[0])
    bl = np.concatenate(bv[1])
    entry = {}
    for lab, x, bx, pv in (("overall", o, bo, PAPER[key][0]), ("last7", last7, bl, PAPER[key][1])):
        m, se = x.mean(), x.std(ddof=1) / math.sqrt(x.size)
        comb = se * math.sqrt(1 + x.size / 1e6)
        d = x - bx
        entry[lab] = dict(
            mean=m,
            se=se,
            gap=m - pv,
            gap_se=(m - pv) / comb,
            diff_vs_default=d.mean(),
            diff_se=d.std(ddof=1) / math.sqrt(x.size),
        )
    res[f"{key} {name}"] = entry
with open(OUT, "w") as fh:
    json.dump({"runs": RUNS, "seed": SEED, "results": res}, fh, indent=1)
for k, e in res.items():
    if isinstance(e, int):
        print(f"{k:45} {e}")
        continue
    print(
        f"{k:45} "
        + "  ".join(
            f"{lab}: {e[lab]['mean']:.1f} ({e[lab]['se']:.1f}) gap {e[lab]['gap']:+.1f} [{e[lab]['gap_se']:+.1f}] "
            f"d {e[lab]['diff_vs_default']:+.1f}±{e[lab]['diff_se']:.1f}"
            for lab in ("overall", "last7")
        )
    )
