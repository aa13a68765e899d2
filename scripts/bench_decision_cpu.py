"""CPU time of one service decision (fold the player's log + decide), by strategy and history length.

    .venv/bin/python scripts/bench_decision_cpu.py [--repeats 200]

Prints median and p95 process CPU milliseconds per decision for 70 and 1,000 days of history
(10% of rewards missing), for each of the paper's six strategy/oracle combinations.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.bandit import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    Policy,
    RegressionOracleConfig,
    UCB1Config,
    UCBTConfig,
    decision_uniforms,
    player_keys,
)

VALUES = (-0.2, -0.1, 0.0)
CONFIGS = {
    "ucb1": BanditConfig(arm_values=VALUES, strategy=UCB1Config(c=2500)),
    "ucbt": BanditConfig(arm_values=VALUES, strategy=UCBTConfig()),
    "egreedy": BanditConfig(arm_values=VALUES, strategy=EGreedyConfig(epsilon=0.11)),
    "edecr": BanditConfig(arm_values=VALUES, strategy=EDecrConfig(epsilon=0.7)),
    "egreedy_reg": BanditConfig(
        arm_values=VALUES, strategy=EGreedyConfig(epsilon=0.11), oracle=RegressionOracleConfig()
    ),
    "edecr_reg": BanditConfig(
        arm_values=VALUES, strategy=EDecrConfig(epsilon=0.7), oracle=RegressionOracleConfig()
    ),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    g = np.random.default_rng(0)
    keys = player_keys(0, ["player-1"])
    print(f"{'strategy':<12} {'days':>5} {'median ms':>10} {'p95 ms':>8}")
    for name, config in CONFIGS.items():
        policy = Policy(config)
        for days in (70, 1000):
            arms = g.integers(0, 3, (1, days))
            rewards = np.rint(g.gamma(2.8, 3100, (1, days)))
            observed = g.random((1, days)) < 0.9
            samples = []
            for _ in range(args.repeats):
                start = time.process_time_ns()
                state = policy.fold(arms, rewards, observed)
                policy.decide(state, days + 1, *decision_uniforms(keys, days + 1))
                samples.append((time.process_time_ns() - start) / 1e6)
            samples.sort()
            median, p95 = samples[len(samples) // 2], samples[int(len(samples) * 0.95)]
            print(f"{name:<12} {days:>5} {median:>10.3f} {p95:>8.3f}")


if __name__ == "__main__":
    main()
