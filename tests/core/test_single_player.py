"""The single-player path (``*_one``, ``decision_uniform_pair``, ``player_key``) == the batch path.

The service decides one player per request on Python floats (see app.bandit.policy); these
tests run random histories and configs through both and require the same bits: the player's row
of a batch of several players (the player plus others with random histories of the same length)
for the state, the oracle's value/stderr/dof/count and the decision (arm, propensity, forced).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.bandit import (
    REASONS,
    BanditConfig,
    Policy,
    PriorBatch,
    decision_uniform_pair,
    decision_uniforms,
    fit_prior,
    player_key,
    player_keys,
)
from app.bandit.oracles import PlayerEstimate, State
from app.repositories.players import LogRow, PlayerLog
from app.services.experiments import CompiledVersion, ExperimentConfig
from app.services.players import compute_decision

STRATEGIES = st.one_of(
    st.builds(dict, kind=st.just("egreedy"), epsilon=st.sampled_from([0.0, 0.11, 0.5, 1.0])),
    st.builds(dict, kind=st.just("edecr"), epsilon=st.sampled_from([0.0, 0.3, 0.7, 1.0, 2.5])),
    st.builds(dict, kind=st.just("ucb1"), c=st.sampled_from([0.0, 1.0, 2500.0])),
    st.builds(
        dict,
        kind=st.just("ucbt"),
        confidence=st.sampled_from([0.9, 0.99, 0.999]),
        normal_beyond_df=st.sampled_from([1, 5, 200]),
        min_pulls=st.integers(2, 4),
    ),
    st.builds(dict, kind=st.just("thompson"), scale=st.sampled_from([0.5, 1.0, 3.0]), min_pulls=st.integers(2, 3)),
    st.builds(dict, kind=st.just("kg"), horizon=st.sampled_from([1, 10, 70]), pulls=st.sampled_from([1, 1, 4]),
              pilot_day=st.sampled_from([None, None, 2, 31])),
)
ORACLES = st.one_of(
    st.just({"kind": "mean"}),
    st.builds(
        dict,
        kind=st.just("regression"),
        lags=st.sampled_from([0, 1, 2, 3, 7]),
        intercept=st.booleans(),
        padding=st.sampled_from(["zero", "skip"]),
        underdetermined=st.sampled_from(["mean", "min_norm"]),
        ridge=st.sampled_from([0.0, 0.0, 1e-3, 0.5, 10.0]),
        scale=st.sampled_from([1.0, 100.0, 10_000.0]),
    ),
)
ARM_VALUES = st.one_of(
    st.just((-0.2, -0.1, 0.0)),
    st.just((-0.1, -0.1, 0.0)),  # tied arm values
    st.just((0.0, 0.0)),
    st.lists(st.sampled_from([-0.3, -0.2, -0.1, -0.0, 0.0, 0.05, 1.5]), min_size=2, max_size=5).map(tuple),
)
# Rewards: service-like step counts, plus signed zeros and fractions for the core's arithmetic.
REWARD = st.one_of(st.integers(0, 20_000).map(float), st.sampled_from([0.0, -0.0, -1.5, 0.25, 1e-300, 7e5]))


def _config(draw: st.DrawFn) -> BanditConfig:
    arm_values = draw(ARM_VALUES)
    return BanditConfig(
        arm_values=arm_values,
        strategy=draw(STRATEGIES),
        oracle=draw(ORACLES),
        forced_pulls=draw(st.integers(0, 3)),
        min_propensity=draw(st.sampled_from([0.0, 0.0, 0.01, 0.05, 1.0 / len(arm_values)])),
    )


def _history(draw: st.DrawFn, n_arms: int, t: int) -> tuple[list[int], list[float], list[bool]]:
    arms = draw(st.lists(st.integers(0, n_arms - 1), min_size=t, max_size=t))
    reward = draw(st.sampled_from([REWARD, REWARD, st.sampled_from([0.0, -0.0])]))  # signed zeros only
    rewards = draw(st.lists(reward, min_size=t, max_size=t))
    p_missing = draw(st.sampled_from([0.0, 0.1, 0.5]))
    observed = draw(st.lists(st.floats(0, 1).map(lambda u: u >= p_missing), min_size=t, max_size=t))
    return arms, rewards, observed


@st.composite
def cases(draw: st.DrawFn, max_t: int = 120) -> tuple[BanditConfig, int, list[tuple[list[int], list[float], list[bool]]]]:
    cfg = _config(draw)
    t = draw(st.integers(0, max_t))
    others = draw(st.integers(1, 3))
    player = draw(st.integers(0, others))  # the player's row in the batch
    hist = [_history(draw, cfg.n_arms, t) for _ in range(others + 1)]
    return cfg, player, hist


def _bits(x: Any) -> bytes:
    return np.asarray(x, dtype=np.float64).tobytes()


def _batch(hist: list[tuple[list[int], list[float], list[bool]]]) -> tuple[Any, Any, Any]:
    t = len(hist[0][0])
    arms = np.array([h[0] for h in hist], dtype=np.int64).reshape(len(hist), t)
    rewards = np.array([h[1] for h in hist], dtype=np.float64).reshape(len(hist), t)
    observed = np.array([h[2] for h in hist], dtype=bool).reshape(len(hist), t)
    return arms, rewards, observed


def _assert_state_row(one: dict[str, Any], batch: State, b: int) -> None:
    assert set(one) == set(batch)
    for key, value in batch.items():
        row = value[:, b] if key in ("xtx", "xty", "factor") else value[b]
        if row.dtype == np.float64:
            assert _bits(one[key]) == row.tobytes(), key
        else:
            assert np.array_equal(np.asarray(one[key]), row) and not isinstance(one[key], np.generic), key


def _assert_estimate_row(one: PlayerEstimate, batch: Any, b: int) -> None:
    assert _bits(one.value) == batch.value[b].tobytes()
    assert one.count == batch.count[b].tolist()
    if batch.stderr is None:
        assert one.stderr is None and one.dof is None
    else:
        assert one.stderr is not None and one.dof is not None
        assert _bits(one.stderr) == batch.stderr[b].tobytes()
        assert one.dof == batch.dof[b].tolist()
    if batch.arm_cov is not None:  # indicator arm effects: the contrast scale matrix and its dof
        assert one.arm_cov is not None and one.effect is None and one.effect_stderr is None
        assert _bits([c for row in one.arm_cov for c in row]) == batch.arm_cov[b].tobytes()
        assert one.effect_dof == int(batch.effect_dof[b]) and type(one.effect_dof) is int
    elif batch.effect is None:
        assert one.effect is None and one.effect_stderr is None and one.effect_dof is None and one.arm_cov is None
    else:
        assert (_bits(one.effect), _bits(one.effect_stderr)) == (batch.effect[b].tobytes(), batch.effect_stderr[b].tobytes())
        assert one.effect_dof == int(batch.effect_dof[b]) and type(one.effect_dof) is int


def _check(cfg: BanditConfig, player: int, hist: list[tuple[list[int], list[float], list[bool]]], day: int) -> None:
    policy = Policy(cfg)
    arms, rewards, observed = _batch(hist)
    batch = policy.fold(arms, rewards, observed)
    one = policy.fold_one(*hist[player])
    _assert_state_row(one, batch, player)
    for with_stderr in (False, True):
        _assert_estimate_row(
            policy.oracle.estimate_one(one, with_stderr), policy.oracle.estimate(batch, with_stderr), player
        )
    ids = [f"p{i}" for i in range(len(hist))]
    keys = player_keys(99, ids)
    d = policy.decide(batch, day, *policy.draws(keys, day))
    got = policy.decide_one(one, day, *policy.draws_one(player_key(99, ids[player]), day))
    assert (got.arm, _bits(got.propensity), got.forced) == (
        int(d.arms[player]),
        d.propensity[player].tobytes(),
        bool(d.forced[player]),
    )
    assert type(got.arm) is int and type(got.propensity) is float and type(got.forced) is bool
    assert _bits(got.probabilities) == d.probabilities[player].tobytes()
    assert got.reason == REASONS[d.reason[player]]
    assert all(type(p) is float for p in got.probabilities)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(), st.integers(1, 4))
def test_single_player_path_equals_batch_row(case: Any, extra_days: int) -> None:
    cfg, player, hist = case
    _check(cfg, player, hist, len(hist[0][0]) + extra_days)


@pytest.mark.parametrize(
    ("arms", "rewards", "observed"),
    [
        ([0, 1, 0], [-0.0, 5.0, -0.0], [True] * 3),  # fold's cumsum: -0.0 + 0.0 = +0.0 on day 1
        ([0, 0, 0], [-0.0, -0.0, -0.0], [True] * 3),  # every day a -0.0 hit: the sum stays -0.0
        ([1, 0, 0], [3.0, -0.0, -0.0], [True] * 3),
        ([0, 0], [7.0, -0.0], [False, True]),
        ([0, 2, 1, 0], [-0.0, -0.0, 0.0, -0.0], [True, True, False, True]),
    ],
)
def test_signed_zero_sums(arms: list[int], rewards: list[float], observed: list[bool]) -> None:
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "ucbt"}, oracle={"kind": "mean"})
    other = ([2] * len(arms), [1.0] * len(arms), [True] * len(arms))
    for player, hist in ((0, [(arms, rewards, observed), other]), (1, [other, (arms, rewards, observed)])):
        _check(cfg, player, hist, len(arms) + 1)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.data())
def test_single_player_path_equals_batch_row_long_history(data: st.DataObject) -> None:
    cfg = _config(data.draw)
    t = data.draw(st.integers(900, 1100))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    hist = []
    for _ in range(3):
        arms = rng.integers(0, cfg.n_arms, t).tolist()
        rewards = rng.integers(0, 20_000, t).astype(float).tolist()
        observed = (rng.random(t) > 0.1).tolist()
        hist.append((arms, rewards, observed))
    _check(cfg, 1, hist, t + 1)


@settings(max_examples=150, deadline=None)
@given(cases(max_t=40), st.text(min_size=1, max_size=12), st.integers(0, 2**63 - 1))
def test_compute_decision_equals_batch_row(case: Any, player_id: str, seed: int) -> None:
    """The service's compute_decision (from its log, steps None = missing) == the batch decision."""
    cfg, player, hist = case
    exp = ExperimentConfig.model_validate(
        {
            "arms": [{"name": f"a{i}", "value": v} for i, v in enumerate(cfg.arm_values)],
            "strategy": cfg.strategy.model_dump(),
            "oracle": cfg.oracle.model_dump(),
            "forced_pulls": cfg.forced_pulls,
            "seed": seed,
        }
    )
    policy = Policy(exp.bandit_config())
    compiled = CompiledVersion(1, 1, exp, policy, tuple(a.name for a in exp.arms))
    hist = [(a, [float(int(abs(x))) for x in r], o) for a, r, o in hist]  # steps are integers
    arms, rewards, observed = _batch(hist)
    t = arms.shape[1]
    ids = [f"o{i}" for i in range(len(hist))]
    ids[player] = player_id
    if len(set(ids)) < len(ids):
        return
    start = dt.date(2024, 1, 1)
    a, r, o = hist[player]
    log = PlayerLog.of(
        LogRow(day + 1, start + dt.timedelta(days=day), a[day], int(r[day]) if o[day] else None) for day in range(t)
    )
    got = compute_decision(compiled, player_id, log)
    ref = policy.decide(policy.fold(arms, rewards, observed), t + 1, *policy.draws(player_keys(seed, ids), t + 1))
    assert (got.arm, _bits(got.propensity), got.forced) == (
        int(ref.arms[player]),
        ref.propensity[player].tobytes(),
        bool(ref.forced[player]),
    )


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**63 - 1), st.lists(st.text(max_size=10), min_size=1, max_size=4), st.integers(0, 10**6))
def test_uniform_pair_and_key_equal_batch(seed: int, ids: list[str], day: int) -> None:
    keys = player_keys(seed, ids)
    u_coin, u_pick = decision_uniforms(keys, day)
    for i, pid in enumerate(ids):
        key = player_key(seed, pid)
        assert key == int(keys[i])
        c, p = decision_uniform_pair(key, day)
        assert (_bits(c), _bits(p)) == (u_coin[i].tobytes(), u_pick[i].tobytes())


# --- the contextual regression oracle (app.bandit.contextual) ----------------------------------

FEATURES = (
    {"name": "temp", "kind": "numeric", "low": -10.0, "high": 40.0, "missing": 15.0},
    {"name": "rain", "kind": "numeric", "low": 0.0, "high": 1.0},  # missing: indicator
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
)
CONTEXT_VALUE = {
    "temp": st.one_of(st.none(), st.sampled_from([-10.0, 0.0, 12.5, 40.0]), st.integers(-10, 40)),
    "rain": st.one_of(st.none(), st.sampled_from([0.0, 0.3, 1.0])),
    "weekend": st.one_of(st.none(), st.booleans()),
    "weather": st.one_of(st.none(), st.sampled_from(["sun", "rain", "snow"])),
}


@st.composite
def context_cases(draw: st.DrawFn, max_t: int = 80) -> tuple[BanditConfig, int, list[Any], list[Any]]:
    """A contextual config, the player's row, histories and per-row per-day context dicts (the
    last day's: today's)."""
    base = _config(draw)
    features = draw(st.lists(st.sampled_from(FEATURES), max_size=4, unique_by=lambda f: f["name"]))
    names = [f["name"] for f in features]
    strategy = base.strategy.model_dump()
    effects = draw(st.sampled_from(["value", "indicator"]))
    inter = draw(st.lists(st.sampled_from(names), unique=True)) if names else []
    oracle = draw(ORACLES.filter(lambda o: o["kind"] == "regression"))
    cfg = BanditConfig(arm_values=base.arm_values, strategy=strategy, forced_pulls=base.forced_pulls,
                       min_propensity=base.min_propensity, pooling=draw(st.sampled_from([None, {}])),
                       oracle={**oracle, "context": features, "arm_effects": effects, "interactions": inter})
    t = draw(st.integers(0, max_t))
    others = draw(st.integers(1, 3))
    player = draw(st.integers(0, others))
    hist = [_history(draw, cfg.n_arms, t) for _ in range(others + 1)]
    ctx = [[{n: draw(CONTEXT_VALUE[n]) for n in names} for _ in range(t + 1)] for _ in range(others + 1)]
    return cfg, player, hist, ctx


def _check_context(cfg: BanditConfig, player: int, hist: list[Any], ctx: list[Any], day: int) -> None:
    policy = Policy(cfg)
    assert policy.contextual == cfg.oracle.contextual  # type: ignore[union-attr]
    arms, rewards, observed = _batch(hist)
    t = arms.shape[1]
    enc = [[policy.encode_context(c) for c in row] for row in ctx]
    c = policy.context_columns
    past = np.array([row[:t] for row in enc], dtype=np.float64).reshape(len(hist), t, c)
    today = np.array([row[t] for row in enc], dtype=np.float64).reshape(len(hist), c)
    batch = policy.fold(arms, rewards, observed, past)
    one = policy.fold_one(*hist[player], enc[player][:t])
    _assert_state_row(one, batch, player)
    one_args: tuple[Any, ...] = (enc[player][t],) if policy.contextual else ()
    batch_args: tuple[Any, ...] = (today,) if policy.contextual else ()
    for with_stderr in (False, True):
        _assert_estimate_row(policy.oracle.estimate_one(one, with_stderr, *one_args),
                             policy.oracle.estimate(batch, with_stderr, *batch_args), player)
    ids = [f"p{i}" for i in range(len(hist))]
    prior = fit_prior(cfg, batch) if cfg.pooling is not None else None  # the players' own prior
    pooled = None if prior is None else PriorBatch.of(cfg, [prior])
    d = policy.decide(batch, day, *policy.draws(player_keys(99, ids), day), prior=prior, context=today)
    got = policy.decide_one(one, day, *policy.draws_one(player_key(99, ids[player]), day), prior=pooled,
                            context=enc[player][t])
    assert (got.arm, _bits(got.propensity), got.forced) == (
        int(d.arms[player]), d.propensity[player].tobytes(), bool(d.forced[player]))
    assert _bits(got.probabilities) == d.probabilities[player].tobytes()
    assert got.reason == REASONS[d.reason[player]]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(context_cases(max_t=30), st.integers(1, 3))
def test_single_player_path_equals_batch_row_with_context(case: Any, extra_days: int) -> None:
    cfg, player, hist, ctx = case
    _check_context(cfg, player, hist, ctx, len(hist[0][0]) + extra_days)


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(context_cases(), st.integers(1, 4))
def test_single_player_path_equals_batch_row_with_context_long(case: Any, extra_days: int) -> None:
    cfg, player, hist, ctx = case
    _check_context(cfg, player, hist, ctx, len(hist[0][0]) + extra_days)
