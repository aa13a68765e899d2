"""CPU time of the bandit computation alone (fold + decide) at a long history, per pair.

The work is the service's per-decision path (``app.services.players.compute_decision``) done
with the core directly: ``Policy.fold_one`` over the player's arms and steps, the decision's two
uniforms, ``Policy.decide_one``.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from app.bandit import BanditConfig, Policy, player_key

__all__ = ["ARMS", "PAIRS", "bandit_cpu", "history"]

ARMS = (-0.2, -0.1, 0.0)
# Every strategy over every oracle, with Table 5's stationary-simulator parameters.
PAIRS: list[tuple[dict[str, Any], dict[str, Any]]] = [
    (strategy, oracle)
    for oracle in ({"kind": "mean"}, {"kind": "regression", "lags": 7})
    for strategy in (
        {"kind": "egreedy", "epsilon": 0.11},
        {"kind": "edecr", "epsilon": 0.7},
        {"kind": "ucb1", "c": 2500},
        {"kind": "ucbt"},
    )
]


def history(days: int) -> tuple[list[int], list[int | None]]:
    """Arms cycling 0, 1, 2 and step counts, every ninth reward missing."""
    arms = [t % 3 for t in range(1, days + 1)]
    steps = [None if t % 9 == 0 else 5000 + (t * 7919) % 3000 for t in range(1, days + 1)]
    return arms, steps


def decide(policy: Policy, seed: int, player: str, arms: list[int], steps: list[int | None]) -> int:
    """One decision for day ``len(arms) + 1``, as the service makes it."""
    state = policy.fold_one(arms, [0.0 if s is None else float(s) for s in steps], [s is not None for s in steps])
    day = len(arms) + 1
    return int(policy.decide_one(state, day, *policy.draws_one(player_key(seed, player), day)).arm)


def bandit_cpu(days: int = 1000, calls: int = 30) -> dict[str, dict[str, float]]:
    """CPU time (thread time) of one decision's bandit work (fold + decide) at ``days`` of history."""
    arms, steps = history(days)
    out: dict[str, dict[str, float]] = {}
    for strategy, oracle in PAIRS:
        config = BanditConfig.model_validate(
            {"arm_values": ARMS, "strategy": strategy, "oracle": oracle, "forced_pulls": 1})
        policy = Policy(config)
        decide(policy, 0, "p", arms, steps)  # warm caches (t table)
        times = []
        for _ in range(calls):
            t0 = time.thread_time()
            decide(policy, 0, "p", arms, steps)
            times.append(time.thread_time() - t0)
        out[f"{strategy['kind']}+{oracle['kind']}"] = {
            "median_ms": statistics.median(times) * 1000,
            "max_ms": max(times) * 1000,
        }
    return out
