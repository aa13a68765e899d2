"""Offline plans in the core (app.bandit.plans): reproducible, the single-player path equal to
the batch row bit for bit, each day the policy's decision on the history plus the plan's earlier
days without rewards, drawn from the plan's own purpose, and respecting the available arms."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.bandit import BanditConfig, Policy, player_key, player_keys
from app.bandit.plans import plan, plan_one
from tests.core.test_single_player import _batch, _bits, cases


@pytest.mark.slow
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=30), st.integers(1, 6), st.booleans())
def test_plan_one_equals_the_batch_row(case: Any, days: int, restrict: bool) -> None:
    cfg, player, hist = case
    policy = Policy(cfg)
    mask = [a != 0 for a in range(cfg.n_arms)] if restrict else None
    arms, rewards, observed = _batch(hist)
    first = arms.shape[1] + 1
    ids = [f"p{i}" for i in range(len(hist))]
    batch = plan(policy, policy.fold(arms, rewards, observed), first, days, player_keys(8, ids),
                 available=None if mask is None else np.array([mask] * len(hist)))
    one = plan_one(policy, *hist[player], first, days, player_key(8, ids[player]), available=mask)
    assert len(one) == len(batch) == days
    for d, b in zip(one, batch, strict=True):
        assert b.probabilities is not None and b.propensity is not None
        assert (d.arm, _bits(d.propensity), d.forced) == (int(b.arms[player]), b.propensity[player].tobytes(),
                                                          bool(b.forced[player]))
        assert _bits(d.probabilities) == b.probabilities[player].tobytes()
        if mask is not None:
            assert d.probabilities[0] == 0.0 and d.arm != 0


def test_a_plan_is_the_policy_without_further_rewards_on_its_own_draws() -> None:
    policy = Policy(BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy={"kind": "edecr", "epsilon": 0.5},
                                 oracle={"kind": "regression", "lags": 2}, min_propensity=0.05))
    rng = np.random.default_rng(3)
    arms = rng.integers(0, 3, 20).tolist()
    rewards = rng.integers(0, 9000, 20).astype(float).tolist()
    observed = (rng.random(20) > 0.2).tolist()
    days = plan_one(policy, arms, rewards, observed, 21, 7, key=12345)
    assert days == plan_one(policy, arms, rewards, observed, 21, 7, key=12345)  # reproducible
    live_differs = 0
    for i, d in enumerate(days):
        history = (arms + [x.arm for x in days[:i]], rewards + [0.0] * i, observed + [False] * i)
        state = policy.fold_one(*history)
        assert d == policy.decide_one(state, 21 + i, *policy.draws_one(12345, 21 + i, plan=True))
        live_differs += d != policy.decide_one(state, 21 + i, *policy.draws_one(12345, 21 + i))
    assert live_differs > 0  # the plan's draws are its own, not the live decisions'


def test_a_plan_in_context_equals_the_batch_row_and_decides_each_day_in_its_context() -> None:
    features = [{"name": "weekend", "kind": "binary", "missing": False},
                {"name": "temp", "kind": "numeric", "low": -10, "high": 30}]
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "egreedy", "epsilon": 0.1},
                                 oracle={"kind": "regression", "lags": 1, "ridge": 0.01, "context": features,
                                         "arm_effects": "indicator", "interactions": ["weekend"]},
                                 min_propensity=0.02))
    rng = np.random.default_rng(5)
    n, t, days = 6, 25, 5
    arms = rng.integers(0, 3, (n, t))
    weekend = rng.random((n, t + days)) < 0.35
    temps = np.round(rng.uniform(-10, 30, (n, t + days)))
    values = [[{"weekend": bool(weekend[i, s]), **({"temp": float(temps[i, s])} if s % 4 else {})}
               for s in range(t + days)] for i in range(n)]
    ctx = np.array([[policy.encode_context(v) for v in row] for row in values])
    rewards = (3000 + 1500 * ((arms == 1) == weekend[:, :t]) + 20 * temps[:, :t]).astype(float)
    observed = rng.random((n, t)) > 0.15
    ids = [f"p{i}" for i in range(n)]
    state = policy.fold(arms, rewards, observed, ctx[:, :t])
    batch = plan(policy, state, t + 1, days, player_keys(2, ids), plan_context=ctx[:, t:])
    for i in range(n):
        one = plan_one(policy, arms[i].tolist(), rewards[i].tolist(), observed[i].tolist(), t + 1, days,
                       player_key(2, ids[i]), context=ctx[i, :t].tolist(), plan_context=ctx[i, t:].tolist())
        for j, (d, b) in enumerate(zip(one, batch, strict=True)):
            assert b.probabilities is not None
            assert (d.arm, _bits(d.probabilities)) == (int(b.arms[i]), b.probabilities[i].tobytes())
            # the day's decision is the policy's in that day's context on the history so far
            history = (arms[i].tolist() + [x.arm for x in one[:j]], rewards[i].tolist() + [0.0] * j,
                       observed[i].tolist() + [False] * j, ctx[i, :t + j].tolist())
            want = policy.decide_one(policy.fold_one(*history), t + 1 + j,
                                     *policy.draws_one(player_key(2, ids[i]), t + 1 + j, plan=True),
                                     context=ctx[i, t + j].tolist())
            assert d == want
    with pytest.raises(ValueError, match="context"):
        plan_one(policy, arms[0].tolist(), rewards[0].tolist(), observed[0].tolist(), t + 1, days, 1)
    # the contexts change the plan
    blind = plan(policy, state, t + 1, days, player_keys(2, ids),
                 plan_context=np.tile(np.array(policy.encode_context(None)), (n, days, 1)))
    assert any(not np.array_equal(a.probabilities, b.probabilities) for a, b in zip(batch, blind, strict=True))
