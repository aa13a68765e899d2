"""The lag-adjusted random-effects prior (``PoolingConfig.coefficients = "residuals"``) and the
knowledge gradient's KG(*) look-ahead and pilot day."""

from __future__ import annotations

from typing import Any

import numpy as np
import pydantic
import pytest

from app.bandit import BanditConfig, Estimate, Policy, fit_prior, player_key, player_keys
from app.bandit.config import KnowledgeGradientConfig
from app.bandit.strategies import KnowledgeGradient
from tests.core.test_pooling import _players
from tests.core.test_pooling_regression import prior_invariances

ARMS = (-0.2, -0.1, 0.0)
ORACLE = {"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3, "padding": "skip",
          "reference_arm": 2}


def _config(strategy: dict[str, Any] | None = None, min_players: int = 5, **oracle: Any) -> BanditConfig:
    return BanditConfig(arm_values=ARMS, strategy=strategy or {"kind": "kg", "horizon": 30}, forced_pulls=0,
                        oracle={**ORACLE, **oracle},
                        pooling={"kind": "empirical_bayes", "coefficients": "residuals", "min_players": min_players})


def _ar_players(seed: int, n: int, t: int, tau: float, explore: float = 0.3) -> tuple[Any, Any, Any]:
    """y_t = 2000 + 0.6 y_{t-1} + e_a + delta_ia + noise: a population of known lag
    dynamics, arm effects e = (-1500, -800, 0) and per-player effects of arms A and B of spread
    ``tau`` (none on the reference arm C: the stacked fit's lag is pooled OLS, which players'
    persistent level differences would bias upward, docs/pooling.md); the noise's standard
    deviation in proportion to the arm's level, as the prior assumes (effects multiply the steps):
    1000 on C (mean level 5000), 840 on B, 700 on A."""
    rng = np.random.default_rng(seed)
    arms = np.where(rng.random((n, t)) < explore, rng.integers(0, 3, (n, t)), 2)
    delta = rng.normal(0.0, tau, (n, 3)) * np.array([1.0, 1.0, 0.0])
    effect = np.array([-1500.0, -800.0, 0.0])
    y = np.empty((n, t))
    prev = np.full(n, 5000.0)
    for d in range(t):
        noise = rng.normal(0.0, 1.0, n) * np.array([700.0, 840.0, 1000.0])[arms[:, d]]  # ~ the arm's level
        y[:, d] = 2000.0 + 0.6 * prev + effect[arms[:, d]] + delta[np.arange(n), arms[:, d]] + noise
        prev = y[:, d]
    return arms, np.rint(y), np.ones((n, t), dtype=bool)


def test_residuals_needs_indicator_effects_an_intercept_and_skip_padding() -> None:
    for bad in ({"padding": "zero"}, {"arm_effects": "value", "reference_arm": 0}, {"intercept": False}):
        with pytest.raises(pydantic.ValidationError, match="residuals"):
            _config(**bad)
    with pytest.raises(pydantic.ValidationError, match="regression oracle"):
        BanditConfig(arm_values=ARMS, strategy={"kind": "kg"}, pooling={"kind": "empirical_bayes",
                                                                         "coefficients": "residuals"})


@pytest.mark.parametrize("lags", [1, 3])
def test_prior_round_trips_does_not_depend_on_the_order_of_players_and_fits_groups_alone(lags: int) -> None:
    cfg = _config(lags=lags)
    for t in (1, 2, 4, 20):  # the arms' means alone (no lagged rows yet), then the stacked fit
        assert prior_invariances(cfg, t).params["fit"] == "residuals"


def test_before_lagged_rows_the_prior_is_the_arms_pooled_means() -> None:
    """After one day (no row has its lag): intercept = the reference arm's mean, arm effects = the
    other arms' means less it, the lag at 0 with the ridge's variance, no spread."""
    cfg = _config()
    arms, rewards, observed = _players(2, 600, 1)
    prior = fit_prior(cfg, Policy(cfg).fold(arms, rewards, observed))
    assert prior is not None
    mean = [rewards[(arms == a) & observed].mean() / 1e4 for a in range(3)]
    coef = prior.params["coef"]
    assert coef[0] == pytest.approx(mean[2], rel=1e-12)
    assert coef[1] == 0.0 and prior.params["coef_var"][1] == pytest.approx(prior.params["sigma2"] / 1e-3)
    assert coef[2] == pytest.approx(mean[0] - mean[2], rel=1e-9)
    assert coef[3] == pytest.approx(mean[1] - mean[2], rel=1e-9)
    assert prior.params["tau2"] == [0.0] * 4
    assert fit_prior(_config(min_players=300), Policy(cfg).fold(arms, rewards, observed)) is None  # < 300 a arm


def test_the_prior_recovers_the_lag_the_arm_effects_and_their_spread() -> None:
    cfg = _config()
    arms, rewards, observed = _ar_players(3, 3000, 40, tau=600.0)
    prior = fit_prior(cfg, Policy(cfg).fold(arms, rewards, observed))
    assert prior is not None
    coef, tau2 = np.array(prior.params["coef"]), np.array(prior.params["tau2"])
    assert coef[1] == pytest.approx(0.6, abs=0.02)  # the lag (stacked fit)
    np.testing.assert_allclose(coef[2:] * 1e4, [-1500.0, -800.0], atol=120.0)  # the arm effects
    assert np.sqrt(prior.params["sigma2"]) * 1e4 == pytest.approx(1000.0, rel=0.05)
    assert np.sqrt(tau2[2]) * 1e4 == pytest.approx(600.0, rel=0.25) and tau2[2] == tau2[3]
    assert tau2[1] == 0.0  # the players share the lag
    flat = fit_prior(cfg, Policy(cfg).fold(*_ar_players(3, 3000, 40, tau=0.0)))
    assert flat is not None and np.sqrt(flat.params["tau2"][2]) * 1e4 < 300.0


@pytest.mark.parametrize("strategy", [{"kind": "kg", "horizon": 30}, {"kind": "kg", "horizon": 30, "pulls": 16},
                                      {"kind": "kg", "horizon": 30, "pulls": 4, "pilot_day": 3},
                                      {"kind": "egreedy", "epsilon": 0.0}])
def test_single_player_decisions_equal_the_batch_rows(strategy: dict[str, Any]) -> None:
    cfg = _config(strategy)
    policy = Policy(cfg)
    arms, rewards, observed = _ar_players(5, 40, 12, tau=800.0, explore=0.9)
    ids = [str(i) for i in range(40)]
    for t in (1, 2, 3, 12):
        state = policy.fold(arms[:, :t], rewards[:, :t], observed[:, :t])
        prior = fit_prior(cfg, state)
        assert prior is not None
        d = policy.decide(state, t + 1, *policy.draws(player_keys(9, ids), t + 1), prior=prior)
        for row in range(40):
            one = policy.fold_one(arms[row, :t].tolist(), rewards[row, :t].tolist(), [True] * t)
            got = policy.decide_one(one, t + 1, *policy.draws_one(player_key(9, ids[row]), t + 1), prior=prior)
            assert got.arm == d.arms[row] and np.asarray(got.probabilities).tobytes() == d.probabilities[row].tobytes()
        if strategy.get("pilot_day") == t + 1:
            assert np.array_equal(d.probabilities, np.full((40, 3), 1 / 3))


def _estimate(value: list[float], stderr: list[float], noise: float) -> Estimate:
    v = np.array([value])
    return Estimate(v, np.array([stderr]), None, np.ones_like(v, dtype=np.int64), noise=np.full_like(v, noise))


def test_kg_star_is_the_best_of_m_observations_and_one_pull_is_the_one_step_score() -> None:
    from scipy.stats import norm

    est = _estimate([0.0, -800.0], [1.0, 1400.0], 4000.0)
    one = KnowledgeGradient(KnowledgeGradientConfig(horizon=70)).scores(est, 2)
    same = KnowledgeGradient(KnowledgeGradientConfig(horizon=70, pulls=1)).scores(est, 2)
    assert one.tobytes() == same.tobytes()
    star = KnowledgeGradient(KnowledgeGradientConfig(horizon=70, pulls=16)).scores(est, 2)

    def bonus(m: int) -> float:
        s = 1400.0**2 / np.sqrt(1400.0**2 + 4000.0**2 / m)
        z = -800.0 / s
        return float(s * (z * norm.cdf(z) + norm.pdf(z)) * (68 + 1 - m) / m)

    assert one[0, 1] == pytest.approx(-800.0 + bonus(1), rel=1e-9)
    assert star[0, 1] == pytest.approx(-800.0 + max(bonus(m) for m in (1, 2, 4, 8, 16)), rel=1e-9)
    assert star[0, 1] > one[0, 1]
    late = KnowledgeGradient(KnowledgeGradientConfig(horizon=70, pulls=16)).scores(est, 67)  # 3 days left: m <= 3
    assert late[0, 1] == pytest.approx(-800.0 + max(bonus(m) * (3 + 1 - m) / (68 + 1 - m) for m in (1, 2)), rel=1e-9)


def test_the_pilot_day_explores_uniformly_that_day_only() -> None:
    kg = KnowledgeGradient(KnowledgeGradientConfig(horizon=70, pilot_day=8))
    assert [kg.explore_probability(t) for t in (1, 7, 8, 9)] == [0.0, 0.0, 1.0, 0.0]
    assert KnowledgeGradient(KnowledgeGradientConfig(horizon=70)).explore_probability(8) == 0.0

