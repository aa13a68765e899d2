"""CPU time of the bandit computation alone (fold + decide) at a long history, per pair.

The work is the service's per-decision path (``app.services.players.compute_decision``) done
with the core directly: ``Policy.fold_one`` over the player's arms and steps, the decision's two
uniforms, ``Policy.decide_one``.

``context_cpu`` times contextual Thompson decisions the same way (``python -m sim.bench.bandit_cpu``):
three context features (a binary, a numeric, a 3-level categorical), one interaction, indicator
arm effects (the arms' joint posterior, ``app.bandit.cubature``) against value arm effects and
the plain regression oracle, ``decide_one`` alone (with probabilities, as the service calls it)
and fold + decide.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

from app.bandit import BanditConfig, Policy, player_key

__all__ = ["ARMS", "CONTEXT_CASES", "PAIRS", "bandit_cpu", "context_cpu", "history"]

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


CONTEXT = (
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "temp", "kind": "numeric", "low": -10.0, "high": 40.0, "missing": 15.0},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
)
_CTX_ORACLE = {"kind": "regression", "lags": 7, "ridge": 0.01, "context": CONTEXT, "interactions": ["weekend"]}
# name: (arm values, oracle); the first is the measured case, the others its baselines
CONTEXT_CASES: dict[str, tuple[tuple[float, ...], dict[str, Any]]] = {
    "thompson+indicator K=3": (ARMS, {**_CTX_ORACLE, "arm_effects": "indicator"}),
    "thompson+value K=3": (ARMS, {**_CTX_ORACLE, "arm_effects": "value"}),
    "thompson+regression K=3": (ARMS, {"kind": "regression", "lags": 7}),
    "thompson+indicator K=6": ((-0.2, -0.1, 0.0, 0.1, 0.2, 0.3), {**_CTX_ORACLE, "arm_effects": "indicator"}),
}


def _day_context(t: int) -> dict[str, Any]:
    """Day t's context: weekends, a temperature cycle, the weather by a fixed hash of t."""
    return {"weekend": t % 7 in (5, 6), "temp": float((t * 13) % 50 - 10),
            "weather": ["sun", "rain", "snow"][(t * 2654435761 >> 11) % 3]}


def _arm(t: int, k: int) -> int:
    """Day t's arm: a fixed hash of t (so that the arms are not aligned with the context's cycles)."""
    return (t * 40503 >> 5) % k


def context_cpu(days: int = 70, calls: int = 30, runs: int = 5) -> dict[str, dict[str, float]]:
    """Median thread CPU of one decision for day ``days + 1`` per case of ``CONTEXT_CASES``: ``decide_ms``
    (``decide_one`` alone) and ``fold_decide_ms`` (fold + decide); each the median over ``runs`` runs
    of the median of ``calls`` calls, the cases interleaved run by run."""
    samples: dict[str, dict[str, list[float]]] = {name: {"decide_ms": [], "fold_decide_ms": []} for name in CONTEXT_CASES}
    prepared = {}
    for name, (arm_values, oracle) in CONTEXT_CASES.items():
        config = BanditConfig.model_validate({"arm_values": arm_values, "strategy": {"kind": "thompson"},
                                              "oracle": oracle, "forced_pulls": 1})
        policy = Policy(config)
        k = len(arm_values)
        arms = [_arm(t, k) for t in range(1, days + 1)]
        _, steps = history(days)
        rewards = [0.0 if s is None else float(s) for s in steps]
        observed = [s is not None for s in steps]
        ctx = [policy.encode_context(_day_context(t)) if policy.contextual else [] for t in range(1, days + 2)]
        args = (arms, rewards, observed, ctx[:days]) if policy.contextual else (arms, rewards, observed)
        draws = policy.draws_one(player_key(0, "p"), days + 1)
        today = ctx[days] if policy.contextual else None
        prepared[name] = (policy, args, draws, today)
        policy.decide_one(policy.fold_one(*args), days + 1, *draws, context=today)  # warm the tables
    for _ in range(runs):
        for name, (policy, args, draws, today) in prepared.items():
            state = policy.fold_one(*args)
            decide_t, total_t = [], []
            for _ in range(calls):
                t0 = time.thread_time()
                policy.decide_one(state, days + 1, *draws, context=today)
                decide_t.append(time.thread_time() - t0)
                t0 = time.thread_time()
                policy.decide_one(policy.fold_one(*args), days + 1, *draws, context=today)
                total_t.append(time.thread_time() - t0)
            samples[name]["decide_ms"].append(statistics.median(decide_t) * 1000)
            samples[name]["fold_decide_ms"].append(statistics.median(total_t) * 1000)
    return {name: {key: statistics.median(v) for key, v in s.items()} for name, s in samples.items()}


if __name__ == "__main__":
    import sys

    n_days = int(sys.argv[1]) if len(sys.argv) > 1 else 70
    for case, figures in context_cpu(n_days).items():
        print(f"{case}: decide {figures['decide_ms']:.3f} ms, fold + decide {figures['fold_decide_ms']:.3f} ms")
