"""Population priors (app.bandit.pooling): the fit, its determinism, the posterior, the policy."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.bandit import (
    REASONS,
    BanditConfig,
    Policy,
    Prior,
    PriorBatch,
    fit_prior,
    fit_priors,
    player_key,
    player_keys,
)
from app.bandit.pooling import posterior, posterior_one
from tests.core.test_single_player import _batch, _bits, cases

ARMS = (-0.2, -0.1, 0.0)


def _config(oracle: dict[str, Any], strategy: dict[str, Any] | None = None, **kw: Any) -> BanditConfig:
    return BanditConfig(arm_values=ARMS, strategy=strategy or {"kind": "ucbt"}, oracle=oracle,
                        pooling={"kind": "empirical_bayes", **kw})


def _players(seed: int, n: int, t: int, spread: float = 0.0) -> tuple[Any, Any, Any]:
    """Histories of n players: random arms, Gamma steps times the arm's effect (+ a per-player shift)."""
    rng = np.random.default_rng(seed)
    arms = rng.integers(0, 3, (n, t))
    shift = rng.uniform(-spread, spread, (n, 3)) if spread else np.zeros((n, 3))
    effect = 1.0 + np.array([-0.1, 0.0, 0.1])[arms] + np.take_along_axis(shift, arms, axis=1)
    rewards = np.rint(rng.gamma(2.8, 3100.0, (n, t)) * effect)
    observed = rng.random((n, t)) > 0.1
    return arms, rewards, observed


def _permute(state: dict[str, Any], perm: Any) -> dict[str, Any]:
    return {k: (v[:, perm] if k in ("xtx", "xty", "factor") else v[perm]) for k, v in state.items()}


ORACLES = [{"kind": "mean"}, {"kind": "regression"}, {"kind": "regression", "lags": 2, "ridge": 0.5},
           {"kind": "regression", "lags": 0, "intercept": False}]


@pytest.mark.parametrize("oracle", ORACLES)
def test_prior_round_trips_through_json_bit_for_bit(oracle: dict[str, Any]) -> None:
    cfg = _config(oracle)
    prior = fit_prior(cfg, Policy(cfg).fold(*_players(1, 300, 25)))
    assert prior is not None
    back = Prior.from_json(prior.to_json())
    assert back == prior and back.to_json() == prior.to_json()
    for key, value in prior.params.items():
        if isinstance(value, list) and value and isinstance(value[0], float):
            assert _bits(back.params[key]) == _bits(value)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(ORACLES), st.integers(0, 2**32 - 1), st.integers(2, 60), st.integers(0, 40),
       st.sampled_from([0.0, 0.2]))
def test_fit_prior_does_not_depend_on_the_order_of_players(oracle: dict[str, Any], seed: int, n: int, t: int,
                                                           spread: float) -> None:
    cfg = _config(oracle)
    state = Policy(cfg).fold(*_players(seed, n, t, spread))
    prior = fit_prior(cfg, state)
    perm = np.random.default_rng(seed).permutation(n)
    again = fit_prior(cfg, _permute(state, perm))
    assert (None if prior is None else prior.to_json()) == (None if again is None else again.to_json())


@pytest.mark.parametrize("oracle", ORACLES)
def test_fit_priors_of_groups_equal_fit_prior_of_each_group(oracle: dict[str, Any]) -> None:
    cfg = _config(oracle)
    state = Policy(cfg).fold(*_players(4, 4 * 50, 30, 0.1))
    groups = fit_priors(cfg, state, 50)
    assert len(groups) == 4 and all(g is not None for g in groups)
    for g in range(4):
        rows = np.arange(g * 50, (g + 1) * 50)
        alone = fit_prior(cfg, _permute(state, rows))
        assert alone is not None and groups[g] is not None and groups[g].to_json() == alone.to_json()


def test_too_few_data_give_no_prior() -> None:
    cfg = _config({"kind": "mean"}, min_players=5)
    policy = Policy(cfg)
    assert fit_prior(cfg, policy.init(10)) is None
    assert fit_prior(cfg, policy.fold(*_players(2, 4, 20))) is None  # 4 players < min_players
    reg = _config({"kind": "regression"})
    assert fit_prior(reg, Policy(reg).fold(*_players(2, 50, 9))) is None  # no fit has residual dof yet


def test_mean_prior_recovers_the_population() -> None:
    """The population's arm means and the spread of the players' arm effects, players' levels aside."""
    cfg = _config({"kind": "mean"})
    rng = np.random.default_rng(7)
    n, t = 4000, 60
    level = rng.normal(0.0, 1500.0, (n, 1))
    mu = level + rng.normal([8000.0, 9000.0, 10000.0], 600.0, (n, 3))
    arms = rng.integers(0, 3, (n, t))
    rewards = np.take_along_axis(mu, arms, axis=1) + rng.normal(0.0, 2000.0, (n, t))
    prior = fit_prior(cfg, Policy(cfg).fold(arms, rewards, np.ones((n, t), dtype=bool)))
    assert prior is not None
    p = prior.params
    np.testing.assert_allclose(p["mean"], [8000.0, 9000.0, 10000.0], atol=60.0)
    np.testing.assert_allclose(np.sqrt(p["sigma2"]), 2000.0, rtol=0.02)
    # tau^2 is the spread of an arm's contrast with the player's other arms: with arms drawn
    # uniformly, tau_a^2 + (the other two arms' tau^2) / 4 = 1.5 * 600^2, an upper reading.
    np.testing.assert_allclose(np.sqrt(p["tau2"]), np.sqrt(1.5) * 600.0, rtol=0.06)
    assert len(set(p["tau2"])) == 1
    assert p["players"] == [n, n, n] and prior.players == n and prior.observations == n * t


def _mean_prior(mean: list[float], tau2: list[float], sigma2: float = 4e6, var: float = 100.0) -> Prior:
    return Prior({"oracle": "mean", "mean": mean, "tau2": tau2, "mean_var": [var] * 3, "sigma2": [sigma2] * 3,
                  "players": [50] * 3}, 50, 1000)


def test_a_player_without_data_gets_the_prior() -> None:
    cfg = _config({"kind": "mean"})
    policy = Policy(cfg)
    prior = _mean_prior([1.0, 2.0, 3.0], [4.0, 9.0, 0.0])
    state = policy.init(2)
    est = posterior(policy.oracle, state, policy.oracle.estimate(state, True), PriorBatch.of(cfg, [prior]), True)
    assert est.value.tolist() == [[1.0, 2.0, 3.0]] * 2
    assert est.stderr is not None and est.dof is not None
    np.testing.assert_array_equal(est.stderr[0], np.sqrt(np.array([4.0, 9.0, 0.0]) + 100.0))
    assert est.dof.tolist() == [[49] * 3] * 2


def test_shrinkage_goes_to_the_players_own_estimate_as_tau_grows() -> None:
    cfg = _config({"kind": "mean"})
    policy = Policy(cfg)
    state = policy.fold(np.array([[0, 1, 2, 0, 1, 2]]), np.array([[5000.0, 9000, 12000, 7000, 9500, 11000]]),
                        np.ones((1, 6), dtype=bool))
    own = policy.oracle.estimate(state, True)
    gaps = []
    for tau2 in (0.0, 1e4, 1e6, 1e8, 1e12):
        est = posterior(policy.oracle, state, own, PriorBatch.of(cfg, [_mean_prior([8000.0] * 3, [tau2] * 3)]), True)
        gaps.append(float(np.abs(est.value - own.value).max()))
        assert est.stderr is not None and own.stderr is not None
        if tau2 == 1e12:
            np.testing.assert_allclose(est.value, own.value, rtol=1e-6)
            np.testing.assert_allclose(est.stderr, np.sqrt(4e6 / 2), rtol=1e-5)  # sigma / sqrt(n)
    level = 53500.0 / 6  # without spread every arm's value is the player's level plus the prior's mean
    assert gaps[0] == pytest.approx(max(abs(6000 - level), abs(9250 - level), abs(11500 - level)))
    assert all(gaps[i] > gaps[i + 1] for i in range(len(gaps) - 1))


def test_regression_prior_without_data_predicts_with_the_population_coefficients() -> None:
    cfg = _config({"kind": "regression", "lags": 1})
    policy = Policy(cfg)
    state = policy.fold(*_players(3, 400, 30))
    prior = fit_prior(cfg, state)
    assert prior is not None
    empty = policy.init(1)
    est = posterior(policy.oracle, empty, policy.oracle.estimate(empty, True), PriorBatch.of(cfg, [prior]), True)
    b = prior.params["coef"]
    scale = cfg.oracle.scale  # type: ignore[union-attr]
    np.testing.assert_allclose(est.value[0], [(b[0] + b[2] * v) * scale for v in ARMS], rtol=1e-9)
    assert est.effect is not None and est.effect_dof is not None
    assert est.effect[0] == pytest.approx(b[2] * scale) and est.effect_dof[0] == prior.params["players"] - 1


def _pooled_with_prior(cfg: BanditConfig, seed: int, spread: float, n: int, t: int,
                       model: str = "levels") -> tuple[BanditConfig, Policy, Any]:
    """The config with pooling (``model`` for the mean oracle), its policy, and the prior of n
    players x t days of the config's shape (its arms and oracle): Gamma steps, each player's
    level shifted by up to +-spread."""
    model = model if cfg.oracle.kind == "mean" else "levels"
    cfg = BanditConfig.model_validate({**cfg.model_dump(), "pooling": {"kind": "empirical_bayes", "model": model}})
    policy = Policy(cfg)
    rng = np.random.default_rng(seed)
    arms = rng.integers(0, cfg.n_arms, (n, t))
    rewards = np.rint(rng.gamma(2.8, 3100.0, (n, t)) * (1.0 + rng.uniform(-spread, spread, (n, 1))))
    return cfg, policy, fit_prior(cfg, policy.fold(arms, rewards, rng.random((n, t)) > 0.1))


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=60), st.integers(1, 3), st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.15]),
       st.sampled_from(["levels", "effects", "arms"]))
def test_single_player_with_a_prior_equals_batch_row(case: Any, extra: int, seed: int, spread: float,
                                                     model: str) -> None:
    cfg, player, hist = case
    cfg, policy, prior = _pooled_with_prior(cfg, seed, spread, 80, 40, model)
    a, r, o = _batch(hist)
    batch = policy.fold(a, r, o)
    day = a.shape[1] + extra
    ids = [f"p{i}" for i in range(len(hist))]
    d = policy.decide(batch, day, *policy.draws(player_keys(5, ids), day), prior=prior)
    got = policy.decide_one(policy.fold_one(*hist[player]), day, *policy.draws_one(player_key(5, ids[player]), day),
                            prior=prior)
    assert (got.arm, _bits(got.propensity), got.forced) == (int(d.arms[player]), d.propensity[player].tobytes(),
                                                             bool(d.forced[player]))
    assert _bits(got.probabilities) == d.probabilities[player].tobytes()
    assert got.reason == REASONS[d.reason[player]]
    # The same prior per row as a PriorBatch: the same decisions.
    rows = policy.decide(batch, day, *policy.draws(player_keys(5, ids), day),
                         prior=PriorBatch.of(cfg, [prior], repeat=len(hist)))
    assert rows.probabilities.tobytes() == d.probabilities.tobytes() and rows.arms.tolist() == d.arms.tolist()


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=60), st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.15]), st.booleans(),
       st.sampled_from(["levels", "effects", "arms"]))
def test_single_player_posterior_equals_the_batch_row_in_every_field(case: Any, seed: int, spread: float,
                                                                     with_stderr: bool, model: str) -> None:
    """posterior_one (Python floats) against posterior (numpy) on every row: value, stderr, dof,
    count and the effect fields, bit for bit, both oracles (whatever the decision reads)."""
    cfg, _, hist = case
    cfg, policy, prior = _pooled_with_prior(cfg, seed, spread, 60, 30, model)
    batch_prior = PriorBatch.of(cfg, [prior])
    a, r, o = _batch(hist)
    state = policy.fold(a, r, o)
    est = posterior(policy.oracle, state, policy.oracle.estimate(state, with_stderr), batch_prior, with_stderr)
    for row, h in enumerate(hist):
        one = posterior_one(policy.oracle, policy.fold_one(*h), batch_prior, with_stderr)
        assert _bits(one.value) == est.value[row].tobytes()
        assert one.count == est.count[row].tolist()
        if not with_stderr:
            assert one.stderr is None and est.stderr is None
            continue
        assert est.stderr is not None and est.dof is not None
        assert _bits(one.stderr) == est.stderr[row].tobytes() and one.dof == est.dof[row].tolist()
        if est.noise is None or one.noise is None:
            assert est.noise is None or prior is None or not np.isfinite(est.noise[row]).any()
        else:
            assert _bits(one.noise) == est.noise[row].tobytes()
        if est.effect is None:
            assert one.effect is None
        else:
            assert est.effect_stderr is not None and est.effect_dof is not None
            assert _bits([one.effect, one.effect_stderr]) == _bits([est.effect[row], est.effect_stderr[row]])
            assert one.effect_dof == int(est.effect_dof[row])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=40), st.integers(1, 3))
def test_rows_without_a_prior_decide_as_unpooled(case: Any, extra: int) -> None:
    """A PriorBatch whose rows have no prior (None) gives every row today's decision, bit for bit."""
    cfg, _, hist = case
    policy = Policy(cfg)
    a, r, o = _batch(hist)
    state = policy.fold(a, r, o)
    day = a.shape[1] + extra
    u = policy.draws(player_keys(3, [str(i) for i in range(len(hist))]), day)
    plain = policy.decide(state, day, *u)
    none = policy.decide(state, day, *u, prior=PriorBatch.of(cfg, [None], repeat=len(hist)))
    for field in ("arms", "propensity", "forced", "probabilities", "reason"):
        assert getattr(plain, field).tobytes() == getattr(none, field).tobytes(), field


def test_pooled_policy_with_a_prior_skips_the_strategys_min_pulls() -> None:
    cfg = _config({"kind": "mean"}, strategy={"kind": "thompson", "min_pulls": 3})
    policy = Policy(cfg)
    state = policy.fold(np.array([[0, 1, 2]]), np.array([[1.0, 2.0, 3.0]]), np.ones((1, 3), dtype=bool))
    u = policy.draws(player_keys(0, ["x"]), 4)
    assert policy.decide(state, 4, *u).forced.tolist() == [True]
    pooled = policy.decide(state, 4, *u, prior=_mean_prior([1.0, 2.0, 3.0], [1.0] * 3))
    assert pooled.forced.tolist() == [False] and math.isclose(float(pooled.probabilities.sum()), 1.0)


def test_players_with_equal_rows_and_a_hash_collision_keep_the_order_free_fit() -> None:
    """Identical players (equal state rows) and rows that differ only in a zero's sign."""
    cfg = _config({"kind": "mean"})
    policy = Policy(cfg)
    arms, rewards, observed = _players(11, 30, 12)
    arms[10:20], rewards[10:20], observed[10:20] = arms[0], rewards[0], observed[0]  # 11 equal players
    state = policy.fold(arms, rewards, observed)
    prior = fit_prior(cfg, state)
    assert prior is not None
    for seed in range(5):
        perm = np.random.default_rng(seed).permutation(30)
        again = fit_prior(cfg, _permute(state, perm))
        assert again is not None and again.to_json() == prior.to_json()
