"""Context features in the regression oracle (app.bandit.context, app.bandit.contextual)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from app.bandit import (
    BanditConfig,
    Policy,
    PriorBatch,
    RegressionOracle,
    RegressionOracleConfig,
    fit_prior,
    player_key,
    player_keys,
)
from app.bandit.context import ContextError, column_names, encode, validate, value_columns
from app.bandit.contextual import ContextualRegressionOracle

FEATURES: list[dict[str, Any]] = [
    {"name": "temp", "kind": "numeric", "low": -10.0, "high": 40.0, "missing": 15.0},
    {"name": "weekend", "kind": "binary"},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"], "missing": "sun"},
]


def _cfg(strategy: dict[str, Any], **oracle: Any) -> BanditConfig:
    return BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=strategy, oracle={"kind": "regression", **oracle})


def test_columns_and_encoding() -> None:
    feats = RegressionOracleConfig(context=FEATURES).context
    assert column_names(feats) == ["temp", "weekend", "weekend:missing", "weather=rain", "weather=snow"]
    assert value_columns(feats, "weather") == [3, 4] and value_columns(feats, "weekend") == [1]
    assert encode(feats, {"temp": 20, "weekend": True, "weather": "snow"}) == [20.0, 1.0, 0.0, 0.0, 1.0]
    assert encode(feats, {}) == [15.0, 0.0, 1.0, 0.0, 0.0]  # defaults; weekend's missing indicator
    assert encode(feats, {"temp": None, "weekend": False}) == [15.0, 0.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("values", "feature", "reason"),
    [
        ({"tmp": 3}, "tmp", "unknown"),
        ({"temp": "warm"}, "temp", "type"),
        ({"temp": True}, "temp", "type"),
        ({"temp": 41}, "temp", "range"),
        ({"temp": float("nan")}, "temp", "type"),
        ({"weekend": 1}, "weekend", "type"),
        ({"weather": "fog"}, "weather", "range"),
        ({"weather": 2}, "weather", "type"),
    ],
)
def test_invalid_context(values: dict[str, Any], feature: str, reason: str) -> None:
    feats = RegressionOracleConfig(context=FEATURES).context
    with pytest.raises(ContextError) as err:
        validate(feats, values)
    assert (err.value.feature, err.value.reason) == (feature, reason)


@pytest.mark.parametrize(
    "oracle",
    [
        {"context": [{"name": "x", "kind": "numeric"}]},  # no range
        {"context": [{"name": "x", "kind": "numeric", "low": 1.0, "high": 1.0}]},
        {"context": [{"name": "x", "kind": "binary", "levels": ["a", "b"]}]},
        {"context": [{"name": "x", "kind": "categorical", "levels": ["a", "a"]}]},
        {"context": [{"name": "x", "kind": "categorical", "levels": ["a", "b"], "missing": "c"}]},
        {"context": [{"name": "x", "kind": "binary", "missing": 0.0}]},
        {"context": [{"name": "x", "kind": "binary"}, {"name": "x", "kind": "binary"}]},
        {"context": [{"name": "x", "kind": "binary"}], "interactions": ["y"]},
        {"arm_effects": "both"},
    ],
)
def test_invalid_config(oracle: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        RegressionOracleConfig(**oracle)


def test_refusals() -> None:
    _cfg({"kind": "thompson"}, arm_effects="indicator")  # correlated arms: app.bandit.cubature
    with pytest.raises(ValidationError, match="thompson with arm_effects=indicator supports at most 6 arms"):
        BanditConfig(arm_values=tuple(float(v) for v in range(7)), strategy={"kind": "thompson"},
                     oracle={"kind": "regression", "arm_effects": "indicator"})
    BanditConfig(arm_values=tuple(float(v) for v in range(7)), strategy={"kind": "ucbt"},
                 oracle={"kind": "regression", "arm_effects": "indicator"})
    _cfg({"kind": "thompson"}, context=FEATURES, interactions=["weekend"])  # value arm effects: supported
    _cfg({"kind": "thompson"}, context=FEATURES)  # context as main effects only: supported
    policy = Policy(_cfg({"kind": "ucbt"}, context=FEATURES))
    with pytest.raises(ValueError, match="has context features: pass"):
        policy.decide(policy.init(1), 1, np.zeros(1), np.zeros(1))


def _history(rng: np.random.Generator, n: int, t: int) -> tuple[Any, Any, Any]:
    return rng.integers(0, 3, (n, t)), rng.integers(0, 20_000, (n, t)).astype(float), rng.random((n, t)) > 0.1


@pytest.mark.parametrize("strategy", [{"kind": "egreedy", "epsilon": 0.1}, {"kind": "ucbt"}, {"kind": "thompson"}])
@pytest.mark.parametrize("oracle", [{}, {"context": ()}, {"lags": 2, "ridge": 0.5, "padding": "skip"}])
def test_no_context_is_the_paper_oracle_bit_for_bit(strategy: dict[str, Any], oracle: dict[str, Any]) -> None:
    """A config without context features is the paper's oracle: the same class, and any context
    passed to it is ignored, so every decision's bits are those of today's code path."""
    cfg = _cfg(strategy, **oracle)
    assert cfg == _cfg(strategy, **{k: v for k, v in oracle.items() if k != "context"})
    policy = Policy(cfg)
    assert type(policy.oracle) is RegressionOracle and not policy.contextual and policy.context_columns == 0
    arms, rewards, observed = _history(np.random.default_rng(1), 5, 30)
    state = policy.fold(arms, rewards, observed)
    with_ctx = policy.fold(arms, rewards, observed, np.ones((5, 30, 2)))
    for key in state:
        assert state[key].tobytes() == with_ctx[key].tobytes()
    draws = policy.draws(player_keys(3, [str(i) for i in range(5)]), 31)
    a = policy.decide(state, 31, *draws)
    b = policy.decide(state, 31, *draws, context=np.ones((5, 2)))
    assert a.arms.tobytes() == b.arms.tobytes() and a.probabilities.tobytes() == b.probabilities.tobytes()  # type: ignore[union-attr]
    one = policy.fold_one(arms[2].tolist(), rewards[2].tolist(), observed[2].tolist(), [[1.0]] * 30)
    got = policy.decide_one(one, 31, *policy.draws_one(int(player_keys(3, ["2"])[0]), 31), context=[1.0])
    assert (got.arm, got.probabilities) == (int(a.arms[2]), tuple(a.probabilities[2].tolist()))  # type: ignore[index]


def test_mean_oracle_ignores_context() -> None:
    policy = Policy(BanditConfig(arm_values=(0.0, 1.0), strategy={"kind": "ucbt"}))
    arms, rewards, observed = _history(np.random.default_rng(2), 3, 20)
    arms = arms % 2
    state = policy.fold(arms, rewards, observed, np.ones((3, 20, 4)))
    draws = policy.draws(player_keys(1, ["a", "b", "c"]), 21)
    a, b = policy.decide(state, 21, *draws), policy.decide(state, 21, *draws, context=np.ones((3, 4)))
    assert a.probabilities.tobytes() == b.probabilities.tobytes()  # type: ignore[union-attr]


@pytest.mark.parametrize("oracle", [{"lags": 0}, {"lags": 3}, {"lags": 2, "padding": "skip", "ridge": 0.1}])
def test_generic_fit_without_context_agrees_with_the_paper_oracle(oracle: dict[str, Any]) -> None:
    """The contextual class on the paper's features computes the paper's fit (to rounding)."""
    cfg = RegressionOracleConfig(**oracle)
    values = (-0.2, -0.1, 0.0)
    paper, generic = RegressionOracle(cfg, values), ContextualRegressionOracle(cfg, values)
    arms, rewards, observed = _history(np.random.default_rng(3), 6, 40)
    s1, s2 = paper.fold(arms, rewards, observed), generic.fold(arms, rewards, observed)
    e1, e2 = paper.estimate(s1, True), generic.estimate(s2, True)
    for x, y in ((e1.value, e2.value), (e1.stderr, e2.stderr), (e1.effect, e2.effect),
                 (e1.effect_stderr, e2.effect_stderr)):
        np.testing.assert_allclose(y, x, rtol=1e-9)  # type: ignore[arg-type]
    assert np.array_equal(e1.dof, e2.dof)  # type: ignore[arg-type]


@pytest.mark.parametrize(("ridge", "padding"), [(0.0, "zero"), (0.01, "skip")])
def test_the_running_factor_is_the_least_squares_fit(ridge: float, padding: str) -> None:
    """The contextual oracle's running factor (each fitted row rotated in, a refactor at every
    REFACTOR_ROWS-th fitted row, an empty column dropped until it fills) gives the direct solution
    of the normal equations, and the single-player fold and estimate its bits; an arm not played
    yet leaves the unpenalized fit unused, and once played (across refactors) the fit is usable."""
    features = [FEATURES[0], {"name": "weekend", "kind": "binary", "missing": False}]
    cfg = RegressionOracleConfig(lags=2, ridge=ridge, padding=padding, context=features, arm_effects="indicator",
                                 interactions=["weekend"])
    oracle = ContextualRegressionOracle(cfg, (-0.2, -0.1, 0.0))
    p, rng = oracle.n_coef, np.random.default_rng(5)
    n = 5
    arms, rewards, observed = _history(rng, n, 45)
    arms[:, :20] %= 2  # arm 3 first played on day 21: its columns stay empty over two refactors
    ctx = np.stack([rng.uniform(-10.0, 40.0, (n, 45)), (rng.random((n, 45)) < 0.3).astype(float)], axis=2)
    for t in (8, 15, 16, 19, 24, 45):
        state = oracle.fold(arms[:, :t], rewards[:, :t], observed[:, :t], ctx[:, :t])
        est = oracle.estimate(state, True, ctx[:, t - 1])
        for b in range(n):
            one = oracle.fold_one(arms[b, :t].tolist(), rewards[b, :t].tolist(), observed[b, :t].tolist(),
                                  ctx[b, :t].tolist())
            assert np.asarray(one["factor"]).tobytes() == state["factor"][:, b].tobytes()
            got = oracle.estimate_one(one, True, ctx[b, t - 1].tolist())
            assert np.asarray(got.value).tobytes() == est.value[b].tobytes()
            assert np.asarray(got.stderr).tobytes() == est.stderr[b].tobytes()  # type: ignore[index]
        a = np.zeros((n, p, p))
        for i in range(p):
            for j in range(i + 1):
                a[:, i, j] = a[:, j, i] = state["xtx"][i * (i + 1) // 2 + j]
        a += np.diag([0.0] + [ridge] * (p - 1))
        ev = np.linalg.eigvalsh(a)
        usable = (ev[:, 0] > 1e-12 * ev[:, -1]) & ((state["rows"] > p) | (ridge > 0.0))  # empty columns: 0
        assert usable.any() or t <= 20
        if ridge == 0.0:  # an unused fit decides on the means (no residual dof in the effect field)
            assert np.array_equal(est.effect_dof > 0, usable)  # type: ignore[operator]
        beta = np.linalg.solve(a[usable], state["xty"][:, usable].T[..., None])[..., 0]
        xs = oracle.arm_x(state["lag"][usable], ctx[usable, t - 1])
        direct = np.stack([sum(x[i] * beta[:, i] for i in range(p)) for x in xs], axis=1) * cfg.scale
        np.testing.assert_allclose(est.value[usable], direct, rtol=1e-7)
    assert usable.all()  # day 45: arm 3's columns, empty over the first refactors, are in every fit


@pytest.mark.parametrize(("missing", "ridge"), [(False, 0.0), ("indicator", 1e-6)])
def test_a_middle_arm_best_in_one_context(missing: Any, ridge: float) -> None:
    """Indicator arm effects with an interaction: the fit finds the best arm of each context,
    the middle one on weekends, and a greedy policy follows it. (A missing indicator that is
    never set is a zero column: only a ridge penalty makes that fit determined.)"""
    cfg = _cfg({"kind": "egreedy", "epsilon": 0.0}, lags=0, ridge=ridge, arm_effects="indicator",
               context=[{"name": "weekend", "kind": "binary", "missing": missing}], interactions=["weekend"])
    policy = Policy(cfg)
    c = policy.context_columns
    assert policy.oracle.n_coef == 1 + c + 2 + 2  # type: ignore[union-attr]  # 1, context, arms, interactions
    rng = np.random.default_rng(4)
    n, t = 4, 200
    arms = rng.integers(0, 3, (n, t))
    weekend = rng.random((n, t)) < 2 / 7
    truth = np.array([[5000.0, 5200.0, 6000.0], [5000.0, 7000.0, 4000.0]])  # weekday, weekend
    rewards = truth[weekend.astype(int), arms] + rng.normal(0, 300, (n, t))
    ctx = np.stack([weekend.astype(float), np.zeros((n, t))][:c], axis=2)
    state = policy.fold(arms, rewards, np.ones((n, t), dtype=bool), ctx)
    for w in (0, 1):
        today = np.tile([float(w), 0.0][:c], (n, 1))
        est = policy.oracle.estimate(state, True, today)  # type: ignore[call-arg]
        np.testing.assert_allclose(est.value, np.tile(truth[w], (n, 1)), atol=200)
        assert est.effect is None  # the arms share coefficients: no single O coefficient
        d = policy.decide(state, t + 1, *policy.draws(player_keys(0, list("abcd")), t + 1), context=today)
        assert d.arms.tolist() == [int(np.argmax(truth[w]))] * n


def test_thompson_with_context_main_effects() -> None:
    """Value arm effects, context as main effects: the arms differ in beta_O O_a alone, so the
    sign rule applies; P(best) on the extreme arms follows the O coefficient's posterior."""
    policy = Policy(_cfg({"kind": "thompson"}, lags=1, context=FEATURES))
    rng = np.random.default_rng(5)
    n, t = 3, 120
    arms = rng.integers(0, 3, (n, t))
    temp = rng.uniform(-10, 40, (n, t))
    rewards = 4000 + 50 * temp + 8000 * np.array([-0.2, -0.1, 0.0])[arms] + rng.normal(0, 200, (n, t))
    levels = ["sun", "rain", "snow"]
    ctx = np.array([[policy.encode_context({"temp": float(temp[i, d]), "weekend": bool(rng.random() < 0.3),
                                            "weather": levels[rng.integers(3)]} if d % 9 else {})
                     for d in range(t)] for i in range(n)])
    row = policy.encode_context({"temp": 20.0, "weekend": True, "weather": "rain"})
    state = policy.fold(arms, rewards, np.ones((n, t), dtype=bool), ctx)
    d = policy.decide(state, t + 1, *policy.draws(player_keys(0, list("abc")), t + 1), context=np.tile(row, (n, 1)))
    assert d.probabilities is not None
    np.testing.assert_allclose(d.probabilities.sum(axis=1), 1.0)
    assert (d.probabilities[:, 1] == 0.0).all() and (d.probabilities[:, 2] > 0.99).all()


def _moderated(rng: np.random.Generator, n: int, t: int) -> tuple[Any, Any, Any, Any]:
    """Players whose best arm depends on a weekend flag (indicator arms, weekend x arm), each
    with its own level; the context columns [weekend] (missing: the default false)."""
    arms = rng.integers(0, 3, (n, t))
    weekend = rng.random((n, t)) < 2 / 7
    truth = np.array([[5000.0, 5200.0, 6000.0], [5000.0, 7000.0, 4000.0]])
    level = rng.normal(0, 500, (n, 1))
    rewards = truth[weekend.astype(int), arms] + level + rng.normal(0, 300, (n, t))
    return arms, rewards, np.ones((n, t), dtype=bool), weekend.astype(float)[:, :, None]


@pytest.mark.parametrize("strategy", [{"kind": "ucbt"}, {"kind": "egreedy", "epsilon": 0.2}])
def test_pooled_prior_covers_the_context_coefficients(strategy: dict[str, Any]) -> None:
    """DerSimonian-Laird per coefficient covers the context and interaction coefficients; a
    player with two days of data decides from the pooled posterior in today's context (the
    middle arm on a weekend), and its single-player path is its batch row bit for bit."""
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=strategy, pooling={},
                       oracle={"kind": "regression", "lags": 0, "arm_effects": "indicator", "interactions": ["weekend"],
                               "context": [{"name": "weekend", "kind": "binary", "missing": False}]})
    policy = Policy(cfg)
    rng = np.random.default_rng(6)
    prior = fit_prior(cfg, policy.fold(*_moderated(rng, 40, 120)))
    assert prior is not None
    p = policy.oracle.n_coef
    assert p == 1 + 1 + 2 + 2
    for key in ("coef", "tau2", "coef_var"):
        assert len(prior.params[key]) == p
    coef = np.array(prior.params["coef"]) * 10_000  # scaled units
    np.testing.assert_allclose(coef[1:], [0.0, 200.0, 1000.0, 1800.0, -2000.0], atol=150)
    arms, rewards, observed, ctx = _moderated(rng, 3, 6)
    arms = np.tile([0, 1, 2, 0, 1, 2], (3, 1))  # six days, every arm twice: the forced phase is over
    state = policy.fold(arms, rewards, observed, ctx)
    batch = PriorBatch.of(cfg, [prior])
    ids = ["x", "y", "z"]
    for w in (0.0, 1.0):
        today = np.full((3, 1), w)
        d = policy.decide(state, 30, *policy.draws(player_keys(5, ids), 30), prior=prior, context=today)
        assert d.probabilities is not None
        assert np.argmax(d.probabilities, axis=1).tolist() == [2 if w == 0.0 else 1] * 3
        for i, pid in enumerate(ids):
            one = policy.fold_one(arms[i].tolist(), rewards[i].tolist(), observed[i].tolist(), ctx[i].tolist())
            got = policy.decide_one(one, 30, *policy.draws_one(player_key(5, pid), 30), prior=batch, context=[w])
            assert (got.arm, got.probabilities) == (int(d.arms[i]), tuple(d.probabilities[i].tolist()))


@pytest.mark.parametrize("pooled", [False, True])
def test_thompson_with_value_arms_and_an_interaction(pooled: bool) -> None:
    """Value arm effects moderated by a feature: arm a's draw is shared + gamma O_a with
    gamma = beta_O + c beta_Oc, so P(best) on the extreme arms is P(gamma > 0) under its t
    posterior, computed here from the fit directly; the sign flips with the context."""
    from scipy import special

    oracle = {"kind": "regression", "lags": 0, "interactions": ["weekend"],
              "context": [{"name": "weekend", "kind": "binary", "missing": False}]}
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "thompson"}, oracle=oracle,
                       pooling={} if pooled else None)
    policy = Policy(cfg)
    rng = np.random.default_rng(7)
    n, t = 30 if pooled else 3, 80
    arms = rng.integers(0, 3, (n, t))
    weekend = (rng.random((n, t)) < 0.3).astype(float)
    o = np.array([-0.2, -0.1, 0.0])[arms]
    rewards = 5000 + o * (3000 - 8000 * weekend) + rng.normal(0, 150, (n, t))
    state = policy.fold(arms, rewards, np.ones((n, t), dtype=bool), weekend[:, :, None])
    prior = fit_prior(cfg, state) if pooled else None
    assert (prior is not None) == pooled
    ids = [str(i) for i in range(n)]
    for w in (0.0, 1.0):
        today = np.full((n, 1), w)
        d = policy.decide(state, t + 1, *policy.draws(player_keys(2, ids), t + 1), prior=prior, context=today)
        assert d.probabilities is not None
        assert (d.probabilities[:, 1] == 0.0).all()
        best = 2 if w == 0.0 else 0
        assert (d.probabilities[:, best] > 0.99).all()
        if not pooled:  # P(gamma > 0) from the fit itself
            for i in range(n):
                x = np.stack([np.ones(t), weekend[i], o[i], weekend[i] * o[i]], axis=1)
                y = rewards[i] / 10_000
                beta, *_ = np.linalg.lstsq(x, y, rcond=None)
                cov = np.linalg.inv(x.T @ x) * ((y - x @ beta) ** 2).sum() / (t - 4)
                wv = np.array([0.0, 0.0, 1.0, w])
                z = wv @ beta / np.sqrt(wv @ cov @ wv)
                np.testing.assert_allclose(d.probabilities[i, 2], special.stdtr(t - 4, z), rtol=1e-9, atol=1e-12)
        batch = PriorBatch.of(cfg, [prior]) if pooled else None
        for i in range(3):
            one = policy.fold_one(arms[i].tolist(), rewards[i].tolist(), [True] * t, weekend[i, :, None].tolist())
            got = policy.decide_one(one, t + 1, *policy.draws_one(player_key(2, ids[i]), t + 1), prior=batch,
                                    context=[w])
            assert (got.arm, got.probabilities) == (int(d.arms[i]), tuple(d.probabilities[i].tolist()))


@pytest.mark.parametrize("pooled", [False, True])
def test_thompson_with_indicator_arms_and_an_interaction(pooled: bool) -> None:
    """Indicator arm effects, arm 2's effect reversed on weekends: the oracle's contrast scale
    matrix is sigma^2 D (X'X)^-1 D' of the fit computed directly (D: the arms' columns minus arm
    1's in today's context), the probabilities follow the context, and the one-player path is
    the batch row bit for bit (pooled too)."""
    oracle = {"kind": "regression", "lags": 0, "arm_effects": "indicator", "interactions": ["weekend"],
              "context": [{"name": "weekend", "kind": "binary", "missing": False}]}
    cfg = BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy={"kind": "thompson"}, oracle=oracle,
                       pooling={} if pooled else None)
    policy = Policy(cfg)
    rng = np.random.default_rng(11)
    n, t = 30 if pooled else 4, 80
    arms = rng.integers(0, 3, (n, t))
    weekend = (rng.random((n, t)) < 0.4).astype(float)
    rewards = 5000 + 1000 * (arms == 1) * (1 - 2 * weekend) + 300 * (arms == 2) + rng.normal(0, 300, (n, t))
    state = policy.fold(arms, rewards, np.ones((n, t), dtype=bool), weekend[:, :, None])
    prior = fit_prior(cfg, state) if pooled else None
    assert (prior is not None) == pooled
    ids = [str(i) for i in range(n)]
    for w in (0.0, 1.0):
        today = np.full((n, 1), w)
        est = policy.oracle.estimate(state, True, today)  # type: ignore[call-arg]
        assert est.arm_cov is not None and est.effect is None and (est.effect_dof == t - 6).all()
        if not pooled:
            for i in range(n):
                ind = np.stack([arms[i] == 1, arms[i] == 2], axis=1).astype(float)
                x = np.concatenate([np.ones((t, 1)), weekend[i, :, None], ind, weekend[i, :, None] * ind], axis=1)
                y = rewards[i] / 10_000
                beta, *_ = np.linalg.lstsq(x, y, rcond=None)
                cov = np.linalg.inv(x.T @ x) * ((y - x @ beta) ** 2).sum() / (t - 6) * 10_000**2
                dm = np.array([[0, 0, 0, 0, 0, 0], [0, 0, 1, 0, w, 0], [0, 0, 0, 1, 0, w]], dtype=float)
                np.testing.assert_allclose(est.arm_cov[i], dm @ cov @ dm.T, rtol=1e-8, atol=1e-9)
        d = policy.decide(state, t + 1, *policy.draws(player_keys(2, ids), t + 1), prior=prior, context=today)
        assert d.probabilities is not None
        np.testing.assert_allclose(d.probabilities.sum(axis=1), 1.0, atol=1e-15)
        best = 1 if w == 0.0 else 2
        assert (d.probabilities[:, best] > 0.9).all()
        batch = PriorBatch.of(cfg, [prior]) if pooled else None
        for i in range(3):
            one = policy.fold_one(arms[i].tolist(), rewards[i].tolist(), [True] * t, weekend[i, :, None].tolist())
            got = policy.decide_one(one, t + 1, *policy.draws_one(player_key(2, ids[i]), t + 1), prior=batch,
                                    context=[w])
            assert (got.arm, got.probabilities) == (int(d.arms[i]), tuple(d.probabilities[i].tolist()))
    if pooled:  # the pooled posterior is not the players' own fit
        assert prior is not None
        own = policy.decide(state, t + 1, *policy.draws(player_keys(2, ids), t + 1), context=np.zeros((n, 1)))
        pool = policy.decide(state, t + 1, *policy.draws(player_keys(2, ids), t + 1), prior=prior,
                             context=np.zeros((n, 1)))
        assert own.probabilities is not None and pool.probabilities is not None
        assert not np.array_equal(own.probabilities, pool.probabilities)


def test_indicator_thompson_with_a_floor_and_unavailable_arms() -> None:
    """The floor mixes the cubature's probabilities as f + (1 - K f) p; with an arm unavailable the
    rule runs on the other arms' sub-matrix of ``arm_cov`` (the arm gets 0); the one-player path
    is the batch row bit for bit in both."""
    from app.bandit.cubature import contrast_probabilities

    oracle = {"kind": "regression", "lags": 1, "ridge": 0.01, "arm_effects": "indicator", "interactions": ["weekend"],
              "context": [{"name": "weekend", "kind": "binary", "missing": False}]}
    values = (0.0, 1.0, 2.0, 3.0)
    cfg = BanditConfig(arm_values=values, strategy={"kind": "thompson"}, oracle=oracle, min_propensity=0.05)
    plain = Policy(BanditConfig(arm_values=values, strategy={"kind": "thompson"}, oracle=oracle))
    policy = Policy(cfg)
    rng = np.random.default_rng(3)
    n, t = 6, 60
    arms = rng.integers(0, 4, (n, t))
    weekend = (rng.random((n, t)) < 0.3).astype(float)
    rewards = 5000 + 400 * (arms == 2) - 300 * (arms == 3) * weekend + rng.normal(0, 500, (n, t))
    observed = np.ones((n, t), dtype=bool)
    state = policy.fold(arms, rewards, observed, weekend[:, :, None])
    today = np.ones((n, 1))
    ids = [str(i) for i in range(n)]
    draws = policy.draws(player_keys(4, ids), t + 1)
    est = policy.oracle.estimate(state, True, today)  # type: ignore[call-arg]
    assert est.arm_cov is not None and est.effect_dof is not None and (est.effect_dof > 0).all()
    p = contrast_probabilities(est.value, est.arm_cov, est.effect_dof, 1.0)
    d = policy.decide(state, t + 1, *draws, context=today)
    bare = plain.decide(state, t + 1, *draws, context=today)
    assert d.probabilities is not None and bare.probabilities is not None
    assert bare.probabilities.tobytes() == p.tobytes()
    assert d.probabilities.tobytes() == (0.05 + (1 - 4 * 0.05) * p).tobytes()
    avail = np.ones((n, 4), dtype=bool)
    avail[:, 2] = False
    r = policy.decide(state, t + 1, *draws, context=today, available=avail)
    assert r.probabilities is not None and (r.probabilities[:, 2] == 0.0).all() and (r.arms != 2).all()
    cols = np.array([0, 1, 3])
    sub = contrast_probabilities(est.value[:, cols], est.arm_cov[:, cols][:, :, cols], est.effect_dof, 1.0)
    np.testing.assert_array_equal(r.probabilities[:, cols], 0.05 + (1 - 3 * 0.05) * sub)
    for i in range(n):
        one = policy.fold_one(arms[i].tolist(), rewards[i].tolist(), [True] * t, weekend[i, :, None].tolist())
        for mask, ref in ((None, d), (avail[i].tolist(), r)):
            got = policy.decide_one(one, t + 1, *policy.draws_one(player_key(4, ids[i]), t + 1), context=[1.0],
                                    available=mask)
            assert ref.probabilities is not None
            assert (got.arm, got.probabilities) == (int(ref.arms[i]), tuple(ref.probabilities[i].tolist()))
