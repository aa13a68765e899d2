"""The policy: forced exploration, then a strategy over an oracle's estimates.

``Policy(config)`` builds the strategy and oracle named by the config's ``kind`` tags from the
registries below and exposes the pure steps the service and the simulation engine share:

- ``init(n)``, ``update(state, arms, rewards, observed)``, ``fold(arms, rewards, observed)``:
  the oracle's state (see ``app.bandit.oracles``);
- ``decide(state, day, u_coin, u_pick) -> Decision``: the arm for study day ``day`` (1-based)
  and the probability the policy had of choosing it.

Decision rule, per player:

1. Forced exploration: while some arm has fewer than ``k = max(forced_pulls,
   strategy.min_pulls)`` observed rewards, choose arm a with probability
   ``(k - n_a)+ / sum_b (k - n_b)+`` (drawing without replacement from the remaining quota, i.e.
   a uniformly random order of the k pulls per arm when every reward arrives).
2. Otherwise explore with the strategy's probability e_t (``u_coin < e_t``): a uniform arm.
3. Otherwise the arm with the highest score, ties broken uniformly.

The propensity of the chosen arm a is, in phase 1, its quota share; else
``e_t / K + (1 - e_t) * [a is a maximiser] / (number of maximisers)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit.config import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    MeanOracleConfig,
    RegressionOracleConfig,
    UCB1Config,
    UCBTConfig,
)
from app.bandit.oracles import MeanOracle, Oracle, RegressionOracle, State
from app.bandit.strategies import UCB1, UCBT, EDecr, EGreedy, Strategy

__all__ = ["ORACLES", "STRATEGIES", "Decision", "Policy"]

STRATEGIES: dict[str, type[Strategy]] = {
    EGreedyConfig.model_fields["kind"].default: EGreedy,
    EDecrConfig.model_fields["kind"].default: EDecr,
    UCB1Config.model_fields["kind"].default: UCB1,
    UCBTConfig.model_fields["kind"].default: UCBT,
}
ORACLES: dict[str, type[Oracle]] = {
    MeanOracleConfig.model_fields["kind"].default: MeanOracle,
    RegressionOracleConfig.model_fields["kind"].default: RegressionOracle,
}

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Decision:
    """Shapes (n,): the chosen arm, its propensity, and whether it was a forced pull."""

    arms: IntArray
    propensity: FloatArray
    forced: BoolArray


def _row_sum(x: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Sum over the (short) arm axis, column by column: far faster than an axis reduction."""
    total = x[:, 0]
    for a in range(1, x.shape[1]):
        total = total + x[:, a]
    return total


def _pick(weights: FloatArray, total: FloatArray, u: FloatArray) -> IntArray:
    """Index i with probability weights[i] / total per row (total = row sum), by inverse CDF of u."""
    target = u * total
    cum = weights[:, 0]
    idx = (cum <= target).astype(np.int64)
    for a in range(1, weights.shape[1] - 1):
        cum = cum + weights[:, a]
        idx += cum <= target
    return idx


class Policy:
    def __init__(self, config: BanditConfig) -> None:
        self.config = config
        self.strategy: Strategy = STRATEGIES[config.strategy.kind](config.strategy)  # type: ignore[arg-type]
        self.oracle: Oracle = ORACLES[config.oracle.kind](config.oracle, config.arm_values)  # type: ignore[arg-type]
        self.forced_pulls = max(config.forced_pulls, self.strategy.min_pulls)

    @property
    def n_arms(self) -> int:
        return self.config.n_arms

    def init(self, n: int) -> State:
        return self.oracle.init(n)

    def update(
        self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray | None = None
    ) -> State:
        if observed is None:
            observed = np.ones(arms.shape, dtype=bool)
        return self.oracle.update(state, arms, rewards, observed)

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray) -> State:
        return self.oracle.fold(arms, rewards, observed)

    def decide(self, state: State, day: int, u_coin: FloatArray, u_pick: FloatArray) -> Decision:
        if day < 1:
            raise ValueError("day is 1-based")
        k = self.n_arms
        est = self.oracle.estimate(state, with_stderr=self.strategy.needs_stderr)
        scores = self.strategy.scores(est, day)
        scores = np.where(np.isnan(scores), -np.inf, scores)
        top = scores[:, 0]
        for a in range(1, k):
            top = np.maximum(top, scores[:, a])
        best = (scores == top[:, None]).astype(np.float64)
        n_best = _row_sum(best)
        greedy = _pick(best, n_best, u_pick)

        e = self.strategy.explore_probability(day)
        explore = u_coin < e
        uniform = np.minimum((u_pick * k).astype(np.int64), k - 1)
        arms = np.where(explore, uniform, greedy)
        rows = np.arange(arms.shape[0])
        propensity = e / k + (1.0 - e) * best[rows, arms] / n_best

        quota = np.maximum(self.forced_pulls - state["count"], 0).astype(np.float64)
        quota_total = _row_sum(quota)
        forced = quota_total > 0
        if forced.any():
            forced_arm = _pick(quota, quota_total, u_pick)
            arms = np.where(forced, forced_arm, arms)
            share = quota[rows, arms] / np.where(forced, quota_total, 1.0)
            propensity = np.where(forced, share, propensity)
        return Decision(arms, propensity, forced)
