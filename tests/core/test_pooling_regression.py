"""Pooling the regression oracle's coefficients with indicator arm effects
(``PoolingConfig.coefficients = "identified"``): per-coefficient players, the stacked early prior."""

from __future__ import annotations

from typing import Any

import numpy as np
import pydantic
import pytest

from app.bandit import BanditConfig, Policy, Prior, fit_prior, fit_priors, player_keys
from tests.core.test_pooling import _permute, _players

ARMS = (-0.2, -0.1, 0.0)
ORACLE = {"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3}


def _config(coefficients: str = "identified", strategy: dict[str, Any] | None = None, **oracle: Any) -> BanditConfig:
    return BanditConfig(arm_values=ARMS, strategy=strategy or {"kind": "egreedy", "epsilon": 0.0}, forced_pulls=0,
                        oracle={**ORACLE, **oracle},
                        pooling={"kind": "empirical_bayes", "coefficients": coefficients, "min_players": 5})


def test_identified_needs_the_regression_oracle_and_a_ridge() -> None:
    with pytest.raises(pydantic.ValidationError, match="regression oracle"):
        BanditConfig(arm_values=ARMS, strategy={"kind": "kg"}, pooling={"kind": "empirical_bayes",
                                                                         "coefficients": "identified"})
    with pytest.raises(pydantic.ValidationError, match="ridge"):
        _config(ridge=0.0)
    assert _config("every", ridge=0.0).pooling is not None  # the players' full fits need no ridge


@pytest.mark.parametrize("lags", [1, 7])
def test_identified_prior_round_trips_and_does_not_depend_on_the_order_of_players(lags: int) -> None:
    cfg = _config(lags=lags)
    for t in (1, 3, 20):  # the stacked prior (few rows), and the players' own fits
        prior_invariances(cfg, t)


def prior_invariances(cfg: BanditConfig, t: int) -> Prior:
    """The prior of 120 players after ``t`` days: its JSON round trip, the same bits for the
    players in another order, and each group of 40 as that group fitted alone. Returns it."""
    state = Policy(cfg).fold(*(x[:, :t] for x in _players(4, 120, 20, spread=0.2)))
    prior = fit_prior(cfg, state)
    assert prior is not None
    assert Prior.from_json(prior.to_json()) == prior
    again = fit_prior(cfg, _permute(state, np.random.default_rng(t).permutation(120)))
    assert again is not None and again.to_json() == prior.to_json()
    for g, p in enumerate(fit_priors(cfg, state, 40)):
        alone = fit_prior(cfg, _permute(state, np.arange(g * 40, (g + 1) * 40)))
        assert p is not None and alone is not None and p.to_json() == alone.to_json()
    return prior


def test_the_stacked_prior_exists_from_the_second_day_and_fits_the_arms_alone() -> None:
    """After one day (one row a player, its lag a padding 0) "every" has no prior; "identified"
    has the stacked fit: intercept + arm effects from the pooled rows, the lag at 0 with lambda
    the ridge, no spread."""
    rng = np.random.default_rng(1)
    n = 3000
    arms = rng.integers(0, 3, (n, 1))
    rewards = np.rint(np.array([7000.0, 8000.0, 9000.0])[arms] + rng.normal(0.0, 1000.0, (n, 1)))
    observed = np.ones((n, 1), dtype=bool)
    assert fit_prior(_config("every"), Policy(_config("every")).fold(arms, rewards, observed)) is None
    cfg = _config()
    prior = fit_prior(cfg, Policy(cfg).fold(arms, rewards, observed))
    assert prior is not None and prior.params["fit"] == "stacked" and prior.params["tau2"] == [0.0] * 4
    coef = prior.params["coef"]
    assert coef[1] == 0.0  # the lag
    means = [rewards[arms == a].mean() / 1e4 for a in range(3)]
    assert coef[0] == pytest.approx(means[0], abs=1e-6)
    assert coef[2] == pytest.approx(means[1] - means[0], abs=1e-6)
    assert coef[3] == pytest.approx(means[2] - means[0], abs=1e-6)
    lam = prior.params["sigma2"] / prior.params["coef_var"][1]
    assert lam == pytest.approx(1e-3)
    # every player, whatever its own first row, plays the population's best arm on day 2
    policy = Policy(cfg)
    d = policy.decide(policy.fold(arms, rewards, observed), 2, *policy.draws(player_keys(0, [str(i) for i in range(n)]), 2),
                      prior=prior)
    assert (d.arms == 2).all()


def test_a_coefficient_counts_the_players_whose_data_determine_it() -> None:
    """Players who never pulled arm B (index 1) inform the intercept, the lag and C's effect but
    not B's: the prior's players are the 15 who pulled B, and with min_players 16 the fitted
    prior gives way to the stacked one; "every" counts all 60 (the ridge makes their fits usable)."""
    rng = np.random.default_rng(2)
    n, t = 60, 20
    arms = rng.integers(0, 3, (n, t))
    arms[:45] = np.where(arms[:45] == 1, 2, arms[:45])  # 45 players without B
    rewards = np.rint(rng.gamma(2.8, 3100.0, (n, t)) * (1.0 + np.array([-0.1, 0.0, 0.1])[arms]))
    observed = np.ones((n, t), dtype=bool)
    cfg = _config()
    state = Policy(cfg).fold(arms, rewards, observed)
    prior = fit_prior(cfg, state)
    assert prior is not None and prior.players == 15 and "fit" not in prior.params
    strict = BanditConfig.model_validate({**cfg.model_dump(), "pooling": {**cfg.pooling.model_dump(),  # type: ignore[union-attr]
                                                                           "min_players": 16}})
    stacked = fit_prior(strict, state)
    assert stacked is not None and stacked.params["fit"] == "stacked" and stacked.players == 60
    every = _config("every")
    assert fit_prior(every, Policy(every).fold(arms, rewards, observed)).players == 60  # type: ignore[union-attr]


def test_reference_arm_is_a_reparametrization_and_is_validated() -> None:
    """Without a ridge the OLS predictions do not depend on which arm has no indicator."""
    rng = np.random.default_rng(3)
    arms = rng.integers(0, 3, (50, 30))
    rewards = np.rint(rng.gamma(2.8, 3100.0, (50, 30)) * (1.0 + np.array([-0.1, 0.0, 0.1])[arms]))
    observed = rng.random((50, 30)) > 0.1
    est = []
    for ref in (0, 2):
        cfg = BanditConfig(arm_values=ARMS, strategy={"kind": "ucbt"}, oracle={**ORACLE, "ridge": 0.0, "reference_arm": ref})
        policy = Policy(cfg)
        est.append(policy.oracle.estimate(policy.fold(arms, rewards, observed), True))
    np.testing.assert_allclose(est[0].value, est[1].value, rtol=1e-9)
    np.testing.assert_allclose(est[0].stderr, est[1].stderr, rtol=1e-7)  # type: ignore[arg-type]
    with pytest.raises(pydantic.ValidationError, match="indicator"):
        BanditConfig(arm_values=ARMS, strategy={"kind": "ucbt"}, oracle={"kind": "regression", "reference_arm": 1})
    with pytest.raises(pydantic.ValidationError, match="reference_arm"):
        BanditConfig(arm_values=ARMS, strategy={"kind": "ucbt"}, oracle={**ORACLE, "reference_arm": 3})


@pytest.mark.parametrize("lags", [1, 7])
@pytest.mark.parametrize("strategy", [{"kind": "kg", "horizon": 70}, {"kind": "ucbt"}, {"kind": "egreedy", "epsilon": 0.1}])
def test_single_player_posterior_and_decision_equal_the_batch_row(lags: int, strategy: dict[str, Any]) -> None:
    """posterior_one and decide_one against the batch, every field bit for bit (the knowledge
    gradient's noise included), with the stacked prior and with the players' fits' prior."""
    from app.bandit import player_key
    from app.bandit.pooling import PriorBatch, posterior, posterior_one

    cfg = _config(strategy=strategy, lags=lags, reference_arm=2)
    policy = Policy(cfg)
    arms, rewards, observed = _players(7, 40, 25, spread=0.2)
    for t in (1, 2, 25):
        state = policy.fold(arms[:, :t], rewards[:, :t], observed[:, :t])
        prior = fit_prior(cfg, state)
        assert prior is not None and ("fit" in prior.params) == (t < lags + 4)
        batch_prior = PriorBatch.of(cfg, [prior])
        est = posterior(policy.oracle, state, policy.oracle.estimate(state, True), batch_prior, True)
        assert est.noise is not None
        ids = [str(i) for i in range(40)]
        d = policy.decide(state, t + 1, *policy.draws(player_keys(9, ids), t + 1), prior=prior)
        for row in range(40):
            h = (arms[row, :t].tolist(), rewards[row, :t].tolist(), observed[row, :t].tolist())
            one_state = policy.fold_one(*h)
            one = posterior_one(policy.oracle, one_state, batch_prior, True)
            for field in ("value", "stderr", "noise"):
                assert np.asarray(getattr(one, field)).tobytes() == getattr(est, field)[row].tobytes(), (t, row, field)
            assert one.dof == est.dof[row].tolist()  # type: ignore[union-attr]
            got = policy.decide_one(one_state, t + 1, *policy.draws_one(player_key(9, ids[row]), t + 1), prior=prior)
            assert got.arm == d.arms[row] and np.asarray(got.probabilities).tobytes() == d.probabilities[row].tobytes()
