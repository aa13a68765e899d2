"""Drawn arms follow the logged distribution, for every strategy, with and without a floor.

One history (so one state and one logged distribution) decided for many players: each player's
counter-based uniforms differ, so the arms drawn across players are draws from the distribution
the decision logs. A chi-square goodness-of-fit test per (strategy, oracle, floor, day) with fixed
seeds; arms of probability 0 are never drawn; and the same counts must reject a distribution
that is off by a few points (the test has the power to fail).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from app.bandit import BanditConfig, Policy, player_keys

PLAYERS = 40_000
STRATEGIES = [
    {"kind": "egreedy", "epsilon": 0.3},
    {"kind": "edecr", "epsilon": 0.5},
    {"kind": "ucb1", "c": 2000.0},
    {"kind": "ucbt"},
    {"kind": "thompson", "scale": 1.0},
    {"kind": "thompson", "scale": 3.0},
]
ORACLES = [{"kind": "mean"}, {"kind": "regression", "lags": 2}]


def _history(t: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(t)
    arms = np.tile(np.arange(3), t // 3 + 1)[:t]
    rewards = np.rint(7000 + 600 * arms + rng.normal(0, 2500, t))
    return arms, rewards


@pytest.mark.parametrize("floor", [0.0, 0.2])  # no floor, and one that binds on most days
@pytest.mark.parametrize("oracle", ORACLES, ids=["mean", "regression"])
@pytest.mark.parametrize("strategy", STRATEGIES, ids=lambda s: "-".join(f"{v}" for v in s.values()))
@pytest.mark.parametrize("t", [3, 30])  # in the forced phase, and well after it
def test_drawn_arms_follow_the_logged_distribution(strategy: dict, oracle: dict, floor: float, t: int) -> None:
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=strategy, oracle=oracle, forced_pulls=2,
                       min_propensity=floor)
    policy = Policy(cfg)
    arms, rewards = _history(t)
    state = policy.fold(np.tile(arms, (PLAYERS, 1)), np.tile(rewards, (PLAYERS, 1)), np.ones((PLAYERS, t), bool))
    day = t + 1
    keys = player_keys(1234 + t, [f"player-{i}" for i in range(PLAYERS)])
    d = policy.decide(state, day, *policy.draws(keys, day))
    p = d.probabilities[0]
    assert (d.probabilities == p).all()  # one state, one distribution, whatever the uniforms
    assert np.all(p >= floor)
    counts = np.bincount(d.arms, minlength=3)
    assert counts[p == 0].sum() == 0
    live = p > 0
    if live.sum() > 1:
        expected = PLAYERS * p[live]
        assert stats.chisquare(counts[live], expected).pvalue > 1e-4, (counts, expected)
        # power: a distribution shifted by 0.03 between two arms must be rejected
        i, j = np.flatnonzero(live)[:2]
        if min(p[i], p[j]) > 0.05:
            q = p.copy()
            q[i], q[j] = q[i] + 0.03, q[j] - 0.03
            assert stats.chisquare(counts[live], PLAYERS * q[live]).pvalue < 1e-4
