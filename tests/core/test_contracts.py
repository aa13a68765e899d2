"""Contract tests generated for every registered strategy and oracle."""

from __future__ import annotations

import copy
import itertools
import typing

import numpy as np
import pydantic
import pytest

from app.bandit import (
    ORACLES,
    STRATEGIES,
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    KnowledgeGradientConfig,
    MeanOracleConfig,
    OracleConfig,
    Policy,
    RegressionOracleConfig,
    StrategyConfig,
    ThompsonConfig,
    UCB1Config,
    UCBTConfig,
    player_keys,
)

VALUES = (-0.2, -0.1, 0.0)

# Sample configs per kind: every registered kind must appear here (checked below).
STRATEGY_SAMPLES = {
    "egreedy": [EGreedyConfig(epsilon=0.11), EGreedyConfig(epsilon=0.0)],
    "edecr": [EDecrConfig(epsilon=0.7), EDecrConfig(epsilon=1.0)],
    "ucb1": [UCB1Config(c=2500.0)],
    "ucbt": [UCBTConfig()],
    "thompson": [ThompsonConfig(), ThompsonConfig(scale=0.5, min_pulls=3)],
    "kg": [KnowledgeGradientConfig(), KnowledgeGradientConfig(horizon=5)],
}
ORACLE_SAMPLES = {
    "mean": [MeanOracleConfig()],
    "regression": [
        RegressionOracleConfig(),
        RegressionOracleConfig(padding="skip", lags=3),
        RegressionOracleConfig(underdetermined="min_norm"),
        RegressionOracleConfig(ridge=0.5, intercept=False),
    ],
}

CASES = [
    BanditConfig(arm_values=VALUES, strategy=s, oracle=o, forced_pulls=f)
    for s, o, f in itertools.product(
        [c for cs in STRATEGY_SAMPLES.values() for c in cs],
        [c for cs in ORACLE_SAMPLES.values() for c in cs],
        [1, 4],
    )
]
IDS = [f"{c.strategy.kind}-{c.oracle.model_dump_json()}-k{c.forced_pulls}" for c in CASES]


def _union_kinds(union: typing.Any) -> set[str]:
    members = typing.get_args(typing.get_args(union)[0])
    return {m.model_fields["kind"].default for m in members}


def test_registries_are_exhaustive() -> None:
    assert set(STRATEGIES) == _union_kinds(StrategyConfig) == set(STRATEGY_SAMPLES)
    assert set(ORACLES) == _union_kinds(OracleConfig) == set(ORACLE_SAMPLES)


def _simulate(policy: Policy, n: int, days: int, seed: int = 3, observe_p: float = 1.0):
    """Run a synthetic environment; returns per-day states, decisions and the history arrays."""
    env = np.random.default_rng(seed)
    keys = player_keys(seed, [str(i) for i in range(n)])
    level = env.gamma(2.8, 3100, size=(n, 1))
    state = policy.init(n)
    arms_h, rew_h, obs_h, decisions = [], [], [], []
    for t in range(1, days + 1):
        d = policy.decide(state, t, *policy.draws(keys, t))
        rewards = np.rint(level[:, 0] * (1 + 0.1 * d.arms) + env.normal(0, 500, n)).clip(0)
        observed = env.random(n) < observe_p
        state = policy.update(state, d.arms, rewards, observed)
        arms_h.append(d.arms)
        rew_h.append(rewards)
        obs_h.append(observed)
        decisions.append(d)
    return state, decisions, np.stack(arms_h, 1), np.stack(rew_h, 1), np.stack(obs_h, 1)


def _assert_states_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.mark.parametrize("config", CASES, ids=IDS)
class TestPolicyContract:
    def test_shapes_and_ranges(self, config: BanditConfig) -> None:
        policy = Policy(config)
        state, decisions, *_ = _simulate(policy, n=64, days=30)
        for d in decisions:
            assert d.arms.shape == d.propensity.shape == d.forced.shape == (64,)
            assert d.arms.dtype == np.int64
            assert ((d.arms >= 0) & (d.arms < config.n_arms)).all()
            assert ((d.propensity > 0) & (d.propensity <= 1)).all()
        est = policy.oracle.estimate(state, with_stderr=True)
        assert est.value.shape == est.count.shape == (64, config.n_arms)
        assert est.stderr is not None and est.stderr.shape == (64, config.n_arms)

    def test_seeded_repeatability(self, config: BanditConfig) -> None:
        _, d1, a1, r1, _ = _simulate(Policy(config), n=32, days=25)
        _, d2, a2, r2, _ = _simulate(Policy(config), n=32, days=25)
        np.testing.assert_array_equal(a1, a2)
        np.testing.assert_array_equal(r1, r2)
        for x, y in zip(d1, d2, strict=True):
            np.testing.assert_array_equal(x.propensity, y.propensity)

    def test_batch_equals_singles(self, config: BanditConfig) -> None:
        policy = Policy(config)
        n, days = 12, 25
        _, _, arms, rewards, observed = _simulate(policy, n=n, days=days, observe_p=0.8)
        keys = player_keys(3, [str(i) for i in range(n)])
        batch = policy.fold(arms, rewards, observed)
        d_batch = policy.decide(batch, days + 1, *policy.draws(keys, days + 1))
        e_batch = policy.oracle.estimate(batch, with_stderr=True)
        for i in range(n):
            single = policy.fold(arms[i : i + 1], rewards[i : i + 1], observed[i : i + 1])
            d = policy.decide(single, days + 1, *policy.draws(keys[i : i + 1], days + 1))
            assert d.arms[0] == d_batch.arms[i]
            assert d.propensity[0] == d_batch.propensity[i]
            e = policy.oracle.estimate(single, with_stderr=True)
            np.testing.assert_array_equal(e.value[0], e_batch.value[i])
            assert e.stderr is not None and e_batch.stderr is not None
            np.testing.assert_array_equal(e.stderr[0], e_batch.stderr[i])

    def test_fold_equals_sequential_updates(self, config: BanditConfig) -> None:
        policy = Policy(config)
        state, _, arms, rewards, observed = _simulate(policy, n=16, days=40, observe_p=0.7)
        _assert_states_equal(policy.fold(arms, rewards, observed), state)
        _assert_states_equal(policy.fold(arms[:, :0], rewards[:, :0], observed[:, :0]), policy.init(16))

    def test_inputs_not_mutated(self, config: BanditConfig) -> None:
        policy = Policy(config)
        state, _, _arms, rewards, _observed = _simulate(policy, n=8, days=20, observe_p=0.9)
        keys = player_keys(1, [str(i) for i in range(8)])
        before = copy.deepcopy(state)
        u = policy.draws(keys, 21)
        u_before = tuple(None if x is None else x.copy() for x in u)
        d = policy.decide(state, 21, *u)
        policy.oracle.estimate(state, with_stderr=True)
        arms_c, rew_c = d.arms.copy(), rewards[:, 0].copy()
        obs = np.ones(8, dtype=bool)
        policy.update(state, d.arms, rewards[:, 0], obs)
        _assert_states_equal(state, before)
        np.testing.assert_array_equal(u[0], u_before[0])
        np.testing.assert_array_equal(u[1], u_before[1])
        np.testing.assert_array_equal(u[2], u_before[2])  # type: ignore[arg-type]
        np.testing.assert_array_equal(d.arms, arms_c)
        np.testing.assert_array_equal(rewards[:, 0], rew_c)
        assert obs.all()

    def test_forced_exploration_quota(self, config: BanditConfig) -> None:
        policy = Policy(config)
        k = policy.forced_pulls
        _, decisions, arms, _, _ = _simulate(policy, n=200, days=k * config.n_arms)
        assert all(d.forced.all() for d in decisions)
        for a in range(config.n_arms):
            assert ((arms == a).sum(axis=1) == k).all()

    def test_config_round_trip(self, config: BanditConfig) -> None:
        again = BanditConfig.model_validate_json(config.model_dump_json())
        assert again == config
        assert Policy(again).forced_pulls == Policy(config).forced_pulls


@pytest.mark.parametrize(
    ("payload", "field"),
    [
        ({"strategy": {"kind": "egreedy", "epsilon": 1.5}}, "epsilon"),
        ({"strategy": {"kind": "egreedy", "epsilon": float("nan")}}, "epsilon"),
        ({"strategy": {"kind": "edecr", "epsilon": -1}}, "epsilon"),
        ({"strategy": {"kind": "ucb1", "c": -1}}, "c"),
        ({"strategy": {"kind": "ucb1", "c": float("inf")}}, "c"),
        ({"strategy": {"kind": "ucbt", "confidence": 1.0}}, "confidence"),
        ({"strategy": {"kind": "ucbt", "min_pulls": 1}}, "min_pulls"),
        ({"strategy": {"kind": "softmax"}}, "strategy"),  # an unknown kind
        ({"strategy": {"kind": "thompson", "scale": 0.0}}, "scale"),
        ({"strategy": {"kind": "ucbt"}, "min_propensity": 0.5}, "min_propensity"),
        ({"strategy": {"kind": "egreedy", "epsilon": 0.1, "extra": 1}}, "extra"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "lags": -1}}, "lags"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "padding": "x"}}, "padding"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "ridge": -1}}, "ridge"),
        ({"strategy": {"kind": "ucbt"}, "forced_pulls": -1}, "forced_pulls"),
        ({"strategy": {"kind": "ucbt"}, "arm_values": [0.0]}, "arm_values"),
        ({"strategy": {"kind": "ucbt"}, "arm_values": [0.0, True]}, "arm_values"),
        ({"strategy": {"kind": "ucbt"}, "forced_pulls": True}, "forced_pulls"),
        ({"strategy": {"kind": "egreedy", "epsilon": "0.1"}}, "epsilon"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "ridge": False}}, "ridge"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "lags": 7.0}}, "lags"),
        ({"strategy": {"kind": "ucbt"}, "oracle": {"kind": "regression", "intercept": 1}}, "intercept"),
    ],
)
def test_invalid_configs_are_rejected_naming_the_field(payload: dict, field: str) -> None:
    body = {"arm_values": list(VALUES), **payload}
    with pytest.raises(pydantic.ValidationError) as err:
        BanditConfig.model_validate(body)
    assert field in str(err.value)


def test_configs_are_frozen() -> None:
    config = EGreedyConfig(epsilon=0.2)
    with pytest.raises(pydantic.ValidationError):
        config.epsilon = 0.3  # type: ignore[misc]
