"""One player's decision: the service's single-player path against the batch path, same process.

``python docs/scripts/single_decision_bench.py [--calls 300] [--days 5 70 1000] [--only thompson]``

For every strategy/oracle pair and history length it times ``compute_decision`` (the service's
single-player path) and the batch path it replaces (``policy.fold`` on (1, T) arrays,
``player_keys``, ``policy.draws``, ``policy.decide``), interleaved call by call so machine
noise hits both alike, checks they agree, and prints perf_counter medians and their ratio, and the
single path's CPU time (thread time) median. ``--only`` keeps the pairs whose strategy kind
starts with the given text.
The history is sim.bench's (arms cycling, every ninth reward missing); arms -0.2, -0.1, 0.0.
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import time

import numpy as np

from app.bandit import player_keys
from app.repositories.players import LogRow, PlayerLog
from app.services.experiments import CompiledVersion, compile_version
from app.services.players import compute_decision
from sim.bench.bandit_cpu import PAIRS

# every strategy over every oracle, as the service benchmark times them, and Thompson sampling
COMBOS = [*PAIRS, *(({"kind": "thompson"}, oracle) for oracle in ({"kind": "mean"}, {"kind": "regression", "lags": 7}))]


def batch_decision(compiled: CompiledVersion, player_id: str, log: PlayerLog) -> tuple[int, float, bool]:
    """compute_decision as it was: the batch path with a batch of one."""
    policy = compiled.policy
    t_prev = len(log)
    arms = np.fromiter((r.arm_index for r in log), dtype=np.int64, count=t_prev).reshape(1, t_prev)
    rewards = np.fromiter(
        (0.0 if r.steps is None else float(r.steps) for r in log), dtype=np.float64, count=t_prev
    ).reshape(1, t_prev)
    observed = np.fromiter((r.steps is not None for r in log), dtype=np.bool_, count=t_prev).reshape(
        1, t_prev
    )
    state = policy.fold(arms, rewards, observed)
    day = t_prev + 1
    keys = player_keys(compiled.config.seed, [player_id])
    d = policy.decide(state, day, *policy.draws(keys, day))
    assert d.propensity is not None
    return int(d.arms[0]), float(d.propensity[0]), bool(d.forced[0])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--days", type=int, nargs="+", default=[5, 70, 1000])
    p.add_argument("--only", default="", help="only strategies whose kind starts with this")
    args = p.parse_args()
    start = dt.date(2020, 1, 1)
    print(f"{'pair':<22}{'T':>6}{'batch us':>11}{'single us':>11}{'ratio':>8}{'single CPU us':>15}")
    for strategy, oracle in COMBOS:
        if not strategy["kind"].startswith(args.only):
            continue
        compiled = compile_version(
            1,
            1,
            {
                "arms": [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}],
                "strategy": strategy,
                "oracle": oracle,
                "forced_pulls": 1,
                "seed": 0,
            },
        )
        for days in args.days:
            log = PlayerLog.of(
                LogRow(t, start + dt.timedelta(days=t - 1), t % 3, None if t % 9 == 0 else 5000 + (t * 7919) % 3000)
                for t in range(1, days + 1)
            )
            new = compute_decision(compiled, "p", log)
            assert (new.arm, new.propensity, new.forced) == batch_decision(compiled, "p", log)
            calls = args.calls if days <= 100 else max(30, args.calls // 10)
            old_t, new_t, cpu_t = [], [], []
            for _ in range(calls):
                t0 = time.perf_counter()
                batch_decision(compiled, "p", log)
                t1 = time.perf_counter()
                c0 = time.thread_time()
                compute_decision(compiled, "p", log)
                c1 = time.thread_time()
                t2 = time.perf_counter()
                old_t.append(t1 - t0)
                new_t.append(t2 - t1)
                cpu_t.append(c1 - c0)
            o, n = statistics.median(old_t) * 1e6, statistics.median(new_t) * 1e6
            cpu = statistics.median(cpu_t) * 1e6
            name = f"{strategy['kind']}+{oracle['kind']}"
            print(f"{name:<22}{days:>6}{o:>11.1f}{n:>11.1f}{o / n:>8.2f}{cpu:>15.1f}", flush=True)


if __name__ == "__main__":
    main()
