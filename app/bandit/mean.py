"""The mean oracle: each arm's sample mean and the standard error of it (see ``app.bandit.oracles``
for the oracle protocol)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from app.bandit.config import MeanOracleConfig
from app.bandit.estimates import (
    BoolArray,
    Estimate,
    FloatArray,
    IntArray,
    PlayerEstimate,
    PlayerState,
    State,
    _maximum,
)

__all__ = ["MeanOracle"]


def _onehot(arms: IntArray, n_arms: int, observed: BoolArray) -> BoolArray:
    return (arms[..., None] == np.arange(n_arms)) & observed[..., None]


class MeanOracle:
    """Per-arm sample mean; stderr = s_a / sqrt(n_a) with the sample standard deviation s_a."""

    def __init__(self, config: MeanOracleConfig, arm_values: tuple[float, ...]) -> None:
        self.config = config
        self.arm_values = arm_values

    @property
    def n_arms(self) -> int:
        return len(self.arm_values)

    def init(self, n: int) -> State:
        k = self.n_arms
        return {
            "count": np.zeros((n, k), dtype=np.int64),
            "sum": np.zeros((n, k)),
            "sumsq": np.zeros((n, k)),
        }

    def rows(self, state: State, idx: IntArray) -> State:
        """The state of the rows ``idx`` (a copy)."""
        return {key: v[idx] for key, v in state.items()}

    def update(self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        hit = _onehot(arms, self.n_arms, observed)
        r = rewards[:, None]
        return {
            "count": state["count"] + hit,
            "sum": np.where(hit, state["sum"] + r, state["sum"]),
            "sumsq": np.where(hit, state["sumsq"] + r * r, state["sumsq"]),
        }

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        n, t = arms.shape
        if t == 0:
            return self.init(n)
        hit = _onehot(arms, self.n_arms, observed)
        r = np.where(hit, rewards[:, :, None], 0.0)
        # cumsum is a sequential left-to-right sum, the same additions update() performs.
        return {
            "count": hit.sum(axis=1, dtype=np.int64),
            "sum": np.cumsum(r, axis=1)[:, -1],
            "sumsq": np.cumsum(r * r, axis=1)[:, -1],
        }

    def fold_one(self, arms: Sequence[int], rewards: Sequence[float], observed: Sequence[bool]) -> PlayerState:
        """``fold`` for one player's history (sequences of length T), as a ``PlayerState``.

        Mirrors ``fold``: each arm's sum is the same left-to-right sum of its rewards. ``fold``'s
        cumsum also adds 0.0 on the days the arm is not hit, which changes nothing but the sign
        of a -0.0 running sum (to +0.0, for good: a sum is -0.0 only if both terms are); so this
        skips those additions and restores that sign at the end.
        """
        k = self.n_arms
        count = [0] * k
        total = [0.0] * k
        sumsq = [0.0] * k
        first = True
        for a, r, o in zip(arms, rewards, observed, strict=True):
            if o and 0 <= a < k:  # as _onehot: an arm outside 0..K-1 (an older config's) hits nothing
                count[a] += 1
                if first:  # the cumsum starts with day 0's value itself, not 0.0 + it
                    total[a] = r
                    sumsq[a] = r * r
                else:
                    total[a] = total[a] + r
                    sumsq[a] = sumsq[a] + r * r
            first = False
        t = len(arms)
        for a in range(k):
            if count[a] < t and total[a] == 0.0:
                total[a] = 0.0
        return {"count": count, "sum": total, "sumsq": sumsq}

    def estimate(self, state: State, with_stderr: bool = False) -> Estimate:
        count = state["count"]
        seen = count > 0
        safe_n = np.where(seen, count, 1)
        mean = state["sum"] / safe_n
        value = np.where(seen, mean, np.inf)
        if not with_stderr:
            return Estimate(value, None, None, count)
        two = count > 1
        var = np.maximum(state["sumsq"] - state["sum"] * mean, 0.0) / np.where(two, count - 1, 1)
        stderr = np.where(two, np.sqrt(var / safe_n), np.inf)
        return Estimate(value, stderr, count - 1, count)

    def estimate_one(self, state: PlayerState, with_stderr: bool = False) -> PlayerEstimate:
        """``estimate`` for one player's ``PlayerState``: the same operations on Python floats."""
        count: list[int] = state["count"]
        value: list[float] = []
        stderr: list[float] = []
        for n, total, sumsq in zip(count, state["sum"], state["sumsq"], strict=True):
            safe_n = n if n > 0 else 1
            mean = total / safe_n
            value.append(mean if n > 0 else math.inf)
            if with_stderr:
                var = _maximum(sumsq - total * mean, 0.0) / (n - 1 if n > 1 else 1)
                stderr.append(math.sqrt(var / safe_n) if n > 1 else math.inf)
        if not with_stderr:
            return PlayerEstimate(value, None, None, count)
        return PlayerEstimate(value, stderr, [n - 1 for n in count], count)
