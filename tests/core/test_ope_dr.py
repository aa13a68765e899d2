"""The doubly robust estimator: a bounded direct model and cross-fitted control-variate
coefficients (app.bandit.ope, docs/evaluation.md)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from app.bandit import BanditConfig, EGreedyConfig, MeanOracleConfig, Policy, RegressionOracleConfig
from app.bandit.ope import (
    LoggedDecisions,
    PlayerSums,
    TargetView,
    control_coefficients,
    player_sums,
    summarise,
    target_view,
)


def _sums(ips: np.ndarray, model_term: np.ndarray, decisions: float = 10.0, weight: np.ndarray | None = None) -> PlayerSums:
    g = ips.size
    d = np.full(g, decisions)
    w = d.copy() if weight is None else weight
    zero = np.zeros(g)
    return PlayerSums(decisions=d, reward=ips.copy(), weight=w, weight_sq=w.copy(), ips=ips,
                      dr=ips + model_term, dm=zero, unsupported=zero)


def test_a_model_term_of_zero_gives_coefficients_zero_and_dr_is_ips() -> None:
    rng = np.random.default_rng(1)
    ips = rng.normal(5000, 800, 300) * 10
    ev = summarise(_sums(ips, np.zeros(300)))
    assert ev.dr is not None and ev.ips is not None
    assert ev.dr.estimate == pytest.approx(ev.ips.estimate, rel=1e-12) and ev.dr.se == pytest.approx(ev.ips.se, rel=1e-12)
    controls = np.stack([np.zeros(300), np.zeros(300)], axis=1)
    assert not control_coefficients(ips, np.full(300, 10.0), controls).any()


def test_an_uncorrelated_exploding_model_term_gets_a_coefficient_near_zero() -> None:
    """A model term a thousand times the reward scale, independent of the rewards (as an early,
    barely determined regression fit gives): it dominates the textbook DR, not this one."""
    rng = np.random.default_rng(2)
    g = 1000
    ips = rng.normal(5000, 800, g) * 10
    term = rng.normal(0, 1, g) * np.where(rng.random(g) < 0.02, 5e7, 1e3)  # mean 0, rare huge values
    sums = _sums(ips, term)
    ev, classic = summarise(sums), summarise(sums, dr="classic")
    assert ev.dr is not None and ev.ips is not None and classic.dr is not None
    assert classic.dr.se > 50 * ev.ips.se
    coef = control_coefficients(ips, sums.decisions, (sums.dr - sums.ips)[:, None])
    assert np.abs(coef).max() < 1e-3  # a noise fit on 800 players against residuals of sd 8,000
    assert ev.dr.se < 1.05 * ev.ips.se and abs(ev.dr.estimate - ev.ips.estimate) < ev.ips.se


def test_a_model_term_that_predicts_the_residuals_gets_coefficient_one() -> None:
    rng = np.random.default_rng(3)
    g = 1000
    ips = rng.normal(5000, 800, g) * 10
    d = np.full(g, 10.0)
    resid = ips - ips.sum() / d.sum() * d
    term = -resid + rng.normal(0, 100, g)  # the model explains all but a little of each player's error
    ev = summarise(_sums(ips, term), dr="model")
    coef = control_coefficients(ips, d, term[:, None])
    assert coef == pytest.approx(np.ones((g, 1)), abs=0.01)
    assert ev.dr is not None and ev.ips is not None and ev.dr.se < 0.05 * ev.ips.se


def test_the_weight_control_variate_is_the_model_shifted_by_a_constant() -> None:
    """b_2 multiplies sum_j (1 - w_j): the model term of the constant model q = 1."""
    n, horizon, k = 40, 6, 3
    rng = np.random.default_rng(4)
    logging = rng.dirichlet(np.ones(k), size=(n, horizon))
    arms = np.array([[rng.choice(k, p=logging[i, t]) for t in range(horizon)] for i in range(n)])
    log = LoggedDecisions(arms, rng.integers(0, 9000, (n, horizon)).astype(float), np.ones((n, horizon), bool),
                          np.take_along_axis(logging, arms[..., None], axis=2)[..., 0], logging)
    target = rng.dirichlet(np.ones(k), size=(n, horizon))
    ones = player_sums(log, TargetView(target, np.ones((n, horizon, k))))
    np.testing.assert_allclose(ones.dr - ones.ips, ones.decisions - ones.weight, rtol=1e-12, atol=1e-9)


def test_dr_is_exactly_unbiased_over_every_log_of_three_players() -> None:
    """Three independent players, two days, two arms, a fixed logging distribution and
    deterministic rewards: the expectation of DR over all 4^3 logs (each with its probability)
    is the estimand's value, whatever the model, because each player's coefficients come from
    the other players (cross-fitting)."""
    config = BanditConfig(arm_values=(-0.2, 0.0), strategy=EGreedyConfig(epsilon=0.3), oracle=MeanOracleConfig(),
                          forced_pulls=0)
    logging_p = np.array([[0.3, 0.7], [0.6, 0.4]])  # day 1, day 2
    mu = np.array([[100.0, 300.0], [250.0, 40.0]])  # each day's reward of each arm
    paths = list(itertools.product(range(2), range(2)))  # the four logged arm sequences of a player
    arms = np.array(paths)
    rewards = mu[[0, 1], arms]
    probs = np.broadcast_to(logging_p, (4, 2, 2)).copy()
    log = LoggedDecisions(arms, rewards, np.ones((4, 2), bool), logging_p[[0, 1], arms], probs)
    # fallback fixed (not the pooled mean of the log) so that the model depends on the history only
    view = target_view(config, log, np.full(4, 120.0))
    sums = player_sums(log, view)
    truth = (view.probabilities * mu).sum(axis=2).sum(axis=1) / 2  # per path, per decision
    p_path = logging_p[[0, 1], arms].prod(axis=1)
    assert p_path.sum() == pytest.approx(1.0)
    value = float((p_path * truth).sum())
    expected = {"ips": 0.0, "model+weight": 0.0, "model": 0.0, "classic": 0.0}
    for combo in itertools.product(range(4), repeat=3):
        prob = float(np.prod(p_path[list(combo)]))
        s = sums.take(np.array(combo))
        for kind in ("model+weight", "model", "classic"):
            ev = summarise(s, dr=kind)
            assert ev.dr is not None
            expected[kind] += prob * ev.dr.estimate
        ev = summarise(s)
        assert ev.ips is not None
        expected["ips"] += prob * ev.ips.estimate
    for kind, got in expected.items():
        assert got == pytest.approx(value, rel=1e-12), kind
    # and the coefficients were not trivially 0 on these logs
    combo = np.array([0, 1, 3])
    s = sums.take(combo)
    controls = np.stack([s.dr - s.ips, s.decisions - s.weight], axis=1)
    assert np.abs(control_coefficients(s.ips, s.decisions, controls)).max() > 0


def _regression_log(n: int, horizon: int, seed: int) -> tuple[BanditConfig, LoggedDecisions]:
    config = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=EGreedyConfig(epsilon=0.1),
                          oracle=RegressionOracleConfig(lags=2), forced_pulls=0)
    rng = np.random.default_rng(seed)
    arms = rng.integers(0, 3, (n, horizon))
    rewards = rng.integers(0, 20_000, (n, horizon)).astype(float)
    observed = rng.random((n, horizon)) < 0.8
    return config, LoggedDecisions(arms, rewards, observed, np.full((n, horizon), 1 / 3), np.full((n, horizon, 3), 1 / 3))


def test_direct_model_uses_the_regression_fit_only_with_enough_rows_and_clips_it() -> None:
    config, log = _regression_log(60, 30, 5)
    view = target_view(config, log, np.full(60, 123.0))
    raw = target_view(config, log, np.full(60, 123.0), clip=False, rows_per_coef=0.0)
    policy = Policy(config)
    mean_config = BanditConfig(arm_values=config.arm_values, strategy=config.strategy, oracle=MeanOracleConfig())
    mean_oracle = Policy(mean_config).oracle
    p = 1 + 2 + 1  # intercept, two lags, the arm's value
    for t in range(30):
        h = slice(0, t)
        state = policy.fold(log.arms[:, h], log.rewards[:, h], log.observed[:, h])
        reg = policy.oracle.estimate(state).value
        means = mean_oracle.estimate(mean_oracle.fold(log.arms[:, h], log.rewards[:, h], log.observed[:, h])).value
        seen = log.observed[:, h]
        n_seen = seen.sum(axis=1)
        player_mean = np.where(n_seen > 0, (log.rewards[:, h] * seen).sum(axis=1) / np.maximum(n_seen, 1), 123.0)
        low = np.where(seen, log.rewards[:, h], np.inf).min(axis=1, initial=np.inf)
        high = np.where(seen, log.rewards[:, h], -np.inf).max(axis=1, initial=-np.inf)
        base = np.where((state["rows"] >= 3 * p)[:, None], reg, means)
        base = np.where(np.isfinite(base), base, player_mean[:, None])
        want = np.where((n_seen > 0)[:, None], np.clip(base, low[:, None], high[:, None]), base)
        np.testing.assert_allclose(view.model[:, t], want, rtol=1e-12)
        # without the safeguards: the oracle's own estimate wherever it has one
        finite = np.isfinite(reg)
        np.testing.assert_allclose(raw.model[:, t][finite], reg[finite], rtol=1e-12)
    assert (raw.model != view.model).any()  # some early fits were outside the observed range
    assert np.isfinite(view.model).all()
