"""Hand-computed cases and checks against direct computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from app.bandit import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    MeanOracleConfig,
    Policy,
    RegressionOracleConfig,
    UCB1Config,
    UCBTConfig,
    decision_uniforms,
    player_keys,
    student_t_critical,
)
from app.bandit.oracles import MeanOracle, RegressionOracle
from app.bandit.strategies import UCB1, UCBT, EDecr

VALUES = (-0.2, -0.1, 0.0)
# A small history: arm, reward per day.
HIST_ARMS = np.array([[0, 1, 2, 0, 2, 2]])
HIST_REWARDS = np.array([[100.0, 200.0, 400.0, 120.0, 380.0, 420.0]])
OBS = np.ones_like(HIST_ARMS, dtype=bool)


def _mean_estimate():
    oracle = MeanOracle(MeanOracleConfig(), VALUES)
    return oracle.estimate(oracle.fold(HIST_ARMS, HIST_REWARDS, OBS), with_stderr=True)


def test_mean_oracle_by_hand() -> None:
    est = _mean_estimate()
    np.testing.assert_allclose(est.value[0], [110.0, 200.0, 400.0])
    np.testing.assert_array_equal(est.count[0], [2, 1, 3])
    # arm 0: s = sqrt(((100-110)^2 + (120-110)^2) / 1) = 14.142; stderr = s / sqrt(2) = 10
    # arm 2: mean 400, s^2 = (0 + 400 + 400) / 2 = 400, stderr = 20 / sqrt(3)
    assert est.stderr is not None
    np.testing.assert_allclose(est.stderr[0], [10.0, np.inf, 20 / math.sqrt(3)])


def test_ucb1_by_hand() -> None:
    est = _mean_estimate()
    day = 7
    scores = UCB1(UCB1Config(c=50.0)).scores(est, day)
    expected = [110 + 50 * math.sqrt(2 * math.log(7) / 2), 200 + 50 * math.sqrt(2 * math.log(7) / 1),
                400 + 50 * math.sqrt(2 * math.log(7) / 3)]
    np.testing.assert_allclose(scores[0], expected, rtol=1e-12)


def test_ucbt_by_hand() -> None:
    est = _mean_estimate()
    scores = UCBT(UCBTConfig()).scores(est, 7)
    t1 = stats.t.ppf(0.99, 1)  # arm 0: n=2 -> 1 dof
    t2 = stats.t.ppf(0.99, 2)  # arm 2: n=3 -> 2 dof
    np.testing.assert_allclose(scores[0], [110 + t1 * 10.0, np.inf, 400 + t2 * 20 / math.sqrt(3)])


def test_student_t_critical_against_scipy() -> None:
    dof = np.arange(1, 260)
    crit = student_t_critical(dof)
    expected = np.where(dof > 200, stats.norm.ppf(0.99), stats.t.ppf(0.99, dof))
    np.testing.assert_allclose(crit, expected, rtol=1e-12)
    assert abs(stats.norm.ppf(0.99) - 2.326) < 1e-3
    assert student_t_critical(np.array([0]))[0] == np.inf


@pytest.mark.parametrize("confidence", [0.5, 0.8, 0.9, 0.95, 0.975, 0.99, 0.995, 0.999, 0.9999, 0.7342])
def test_student_t_critical_is_scipy_stats_bit_for_bit(confidence: float) -> None:
    dof = np.arange(0, 260)
    crit = student_t_critical(dof, confidence=confidence, normal_beyond_df=200)
    expected = np.where(dof > 200, stats.norm.ppf(confidence), stats.t.ppf(confidence, np.maximum(dof, 1)))
    expected[0] = np.inf
    assert crit.tobytes() == expected.tobytes()


def test_edecr_exploration_probability() -> None:
    s = EDecr(EDecrConfig(epsilon=0.7))
    assert s.explore_probability(1) == 1.0
    assert s.explore_probability(10) == pytest.approx(10**-0.7)


def _history(n_days: int, seed: int = 0):
    g = np.random.default_rng(seed)
    arms = g.integers(0, 3, size=(1, n_days))
    rewards = np.rint(g.gamma(2.8, 3100, size=(1, n_days)) * (1 + 0.1 * arms))
    return arms, rewards.astype(float)


def _design(arms, rewards, lags: int, intercept: bool, skip: bool):
    y = rewards[0]
    rows, targets = [], []
    for t in range(y.shape[0]):
        if skip and t < lags:
            continue
        lagv = [y[t - 1 - i] if t - 1 - i >= 0 else 0.0 for i in range(lags)]
        rows.append(([1.0] if intercept else []) + lagv + [VALUES[arms[0, t]]])
        targets.append(y[t])
    last = [y[-1 - i] if y.shape[0] - 1 - i >= 0 else 0.0 for i in range(lags)]
    queries = np.array([([1.0] if intercept else []) + last + [v] for v in VALUES])
    return np.array(rows), np.array(targets), queries


@pytest.mark.parametrize(("lags", "intercept", "padding"), [(7, True, "zero"), (3, False, "zero"), (7, True, "skip")])
def test_regression_oracle_matches_direct_least_squares(lags: int, intercept: bool, padding: str) -> None:
    arms, rewards = _history(60)
    oracle = RegressionOracle(RegressionOracleConfig(lags=lags, intercept=intercept, padding=padding), VALUES)
    est = oracle.estimate(oracle.fold(arms, rewards, np.ones_like(arms, dtype=bool)), with_stderr=True)
    x, y, q = _design(arms, rewards, lags, intercept, padding == "skip")
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    np.testing.assert_allclose(est.value[0], q @ beta, rtol=1e-7)
    # standard error of the prediction: sigma^2 q (X'X)^-1 q'
    resid = y - x @ beta
    sigma2 = resid @ resid / (x.shape[0] - x.shape[1])
    se = np.sqrt(sigma2 * np.einsum("ij,jk,ik->i", q, np.linalg.inv(x.T @ x), q))
    assert est.stderr is not None
    np.testing.assert_allclose(est.stderr[0], se, rtol=1e-6)


def test_regression_ridge_matches_closed_form() -> None:
    arms, rewards = _history(30)
    cfg = RegressionOracleConfig(ridge=2.0)
    oracle = RegressionOracle(cfg, VALUES)
    est = oracle.estimate(oracle.fold(arms, rewards, np.ones_like(arms, dtype=bool)))
    x, y, q = _design(arms, rewards / cfg.scale, 7, True, False)
    pen = np.diag([0.0] + [2.0] * 8)
    beta = np.linalg.solve(x.T @ x + pen, x.T @ y)
    np.testing.assert_allclose(est.value[0], q @ beta * cfg.scale, rtol=1e-7)


def test_regression_underdetermined_falls_back_or_uses_min_norm() -> None:
    arms, rewards = _history(6)  # 6 rows < 9 coefficients
    obs = np.ones_like(arms, dtype=bool)
    mean_oracle = MeanOracle(MeanOracleConfig(), VALUES)
    fallback = RegressionOracle(RegressionOracleConfig(), VALUES)
    est = fallback.estimate(fallback.fold(arms, rewards, obs))
    np.testing.assert_array_equal(est.value, mean_oracle.estimate(mean_oracle.fold(arms, rewards, obs)).value)
    cfg = RegressionOracleConfig(underdetermined="min_norm")
    mn = RegressionOracle(cfg, VALUES)
    est = mn.estimate(mn.fold(arms, rewards, obs))
    x, y, q = _design(arms, rewards / cfg.scale, 7, True, False)
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)  # minimum-norm solution
    np.testing.assert_allclose(est.value[0], q @ beta * cfg.scale, rtol=1e-6)


def test_missing_rewards_are_left_out_and_lags_use_observed_rewards() -> None:
    arms, rewards = _history(40, seed=5)
    observed = np.ones_like(arms, dtype=bool)
    observed[0, [3, 10, 11, 25]] = False
    oracle = RegressionOracle(RegressionOracleConfig(), VALUES)
    with_gaps = oracle.estimate(oracle.fold(arms, rewards, observed))
    keep = observed[0]
    compact = oracle.estimate(oracle.fold(arms[:, keep], rewards[:, keep], observed[:, keep]))
    np.testing.assert_array_equal(with_gaps.value, compact.value)


def _config(strategy, oracle=None, forced=1):
    return BanditConfig(arm_values=VALUES, strategy=strategy, oracle=oracle or MeanOracleConfig(), forced_pulls=forced)


@pytest.mark.parametrize(
    "config",
    [_config(EGreedyConfig(epsilon=0.3)), _config(EDecrConfig(epsilon=0.5)),
     _config(EGreedyConfig(epsilon=0.3), RegressionOracleConfig()), _config(UCB1Config(c=100.0), forced=4)],
)
def test_propensity_matches_empirical_frequency(config: BanditConfig) -> None:
    """Many players in the same state: the share choosing each arm matches the stated propensity."""
    policy = Policy(config)
    n = 40_000
    arms = np.tile(np.array([[0, 1, 2, 0, 1, 2, 2, 0, 1, 2, 1, 2]]), (n, 1))
    rewards = np.tile(np.array([[50.0, 60, 70, 52, 61, 72, 69, 51, 59, 71, 60, 73]]), (n, 1))
    obs = np.ones_like(arms, dtype=bool)
    obs[:, 1::5] = config.strategy.kind != "ucb1"
    state = policy.fold(arms, rewards, obs)
    keys = player_keys(11, [str(i) for i in range(n)])
    d = policy.decide(state, 13, *decision_uniforms(keys, 13))
    for a in range(3):
        chosen = d.arms == a
        if not chosen.any():
            continue
        p = d.propensity[chosen][0]
        assert (d.propensity[chosen] == p).all()
        se = math.sqrt(p * (1 - p) / n)
        assert abs(chosen.mean() - p) < 5 * se + 1e-12, (a, chosen.mean(), p)


def test_ties_are_broken_uniformly() -> None:
    policy = Policy(_config(EGreedyConfig(epsilon=0.0)))
    n = 30_000
    arms = np.tile(np.array([[0, 1, 2]]), (n, 1))
    rewards = np.tile(np.array([[10.0, 10.0, 5.0]]), (n, 1))
    state = policy.fold(arms, rewards, np.ones_like(arms, dtype=bool))
    d = policy.decide(state, 4, *decision_uniforms(player_keys(0, [str(i) for i in range(n)]), 4))
    assert set(np.unique(d.arms)) == {0, 1}
    assert abs((d.arms == 0).mean() - 0.5) < 5 * math.sqrt(0.25 / n)
    np.testing.assert_array_equal(d.propensity, 0.5)
