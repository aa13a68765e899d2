"""The probability floor and the logged distribution: ``min_propensity``, ``probabilities``, ``reason``.

Random configs and histories (the single-player tests' generators) through ``Policy.decide``:
every row of ``probabilities`` is a distribution with every entry >= f, the chosen arm's entry is
the propensity (the same float), the floor is exactly the mixture ``f + (1 - K f) p`` of the
unfloored distribution p, and at f = 0 the arms and propensities are those of the decision rule
as it was before the floor existed (a copy of that rule below).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pydantic
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from app.bandit import REASONS, BanditConfig, Decision, Policy, player_keys
from app.bandit.oracles import State
from tests.core.test_single_player import _batch, cases

SETTINGS = settings(max_examples=100, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _decide_without_floor(policy: Policy, state: State, day: int, u_coin: Any, u_pick: Any) -> tuple[Any, Any, Any]:
    """The batch decision rule as it was before ``min_propensity``: (arms, propensity, forced)."""
    k = policy.n_arms
    est = policy.oracle.estimate(state, with_stderr=policy.strategy.needs_stderr)
    scores = policy.strategy.scores(est, day)
    scores = np.where(np.isnan(scores), -np.inf, scores)
    top = scores[:, 0]
    for a in range(1, k):
        top = np.maximum(top, scores[:, a])
    best = (scores == top[:, None]).astype(np.float64)
    n_best = best[:, 0]
    for a in range(1, k):
        n_best = n_best + best[:, a]

    def pick(weights: Any, total: Any, u: Any) -> Any:
        target = u * total
        cum = weights[:, 0]
        idx = (cum <= target).astype(np.int64)
        for a in range(1, weights.shape[1] - 1):
            cum = cum + weights[:, a]
            idx += cum <= target
        return idx

    greedy = pick(best, n_best, u_pick)
    e = policy.strategy.explore_probability(day)
    explore = u_coin < e
    uniform = np.minimum((u_pick * k).astype(np.int64), k - 1)
    arms = np.where(explore, uniform, greedy)
    rows = np.arange(arms.shape[0])
    propensity = e / k + (1.0 - e) * best[rows, arms] / n_best
    quota = np.maximum(policy.forced_pulls - state["count"], 0).astype(np.float64)
    quota_total = quota[:, 0]
    for a in range(1, k):
        quota_total = quota_total + quota[:, a]
    forced = quota_total > 0
    if forced.any():
        arms = np.where(forced, pick(quota, quota_total, u_pick), arms)
        share = quota[rows, arms] / np.where(forced, quota_total, 1.0)
        propensity = np.where(forced, share, propensity)
    return arms, propensity, forced


def _decide(cfg: BanditConfig, hist: Any, day: int, seed: int = 7) -> tuple[Policy, State, Decision, Any, Any, Any]:
    policy = Policy(cfg)
    state = policy.fold(*_batch(hist))
    u_coin, u_pick, u_draw = policy.draws(player_keys(seed, [str(i) for i in range(len(hist))]), day)
    return policy, state, policy.decide(state, day, u_coin, u_pick, u_draw), u_coin, u_pick, u_draw


def _with_floor(cfg: BanditConfig, f: float) -> BanditConfig:
    return cfg.model_copy(update={"min_propensity": f})


@SETTINGS
@given(cases(), st.integers(1, 4), st.integers(0, 2**32))
def test_probabilities_are_a_floored_distribution_holding_the_propensity(case: Any, extra: int, seed: int) -> None:
    cfg, _, hist = case
    day = len(hist[0][0]) + extra
    _, _, d, _, _, _ = _decide(cfg, hist, day, seed)
    n, k = len(hist), cfg.n_arms
    assert d.probabilities.shape == (n, k) and d.probabilities.dtype == np.float64
    assert d.reason.shape == (n,) and d.reason.dtype == np.int8
    assert d.arms.dtype == np.int64 and d.propensity.shape == (n,)
    assert np.all(np.abs(d.probabilities.sum(axis=1) - 1.0) <= 1e-12)
    assert np.all(d.probabilities >= cfg.min_propensity)
    rows = np.arange(n)
    assert d.propensity.tobytes() == d.probabilities[rows, d.arms].tobytes()
    assert np.all(d.probabilities[rows, d.arms] > 0)  # the chosen arm was possible
    assert set(d.reason.tolist()) <= set(range(len(REASONS)))
    assert np.array_equal(d.reason == REASONS.index("forced"), d.forced & (d.reason != REASONS.index("floor")))


@pytest.mark.slow
@SETTINGS
@given(cases(), st.integers(1, 4), st.integers(0, 2**32))
def test_no_floor_decides_as_the_rule_without_floor(case: Any, extra: int, seed: int) -> None:
    cfg, _, hist = case
    assume(cfg.strategy.kind != "thompson")  # the rule before the floor had no sampling strategy
    cfg = _with_floor(cfg, 0.0)
    day = len(hist[0][0]) + extra
    policy, state, d, u_coin, u_pick, _ = _decide(cfg, hist, day, seed)
    arms, propensity, forced = _decide_without_floor(policy, state, day, u_coin, u_pick)
    assert np.array_equal(d.arms, arms)
    assert d.propensity.tobytes() == propensity.tobytes()
    assert np.array_equal(d.forced, forced)
    assert "floor" not in {REASONS[r] for r in d.reason}


@pytest.mark.slow
@SETTINGS
@given(cases(), st.integers(1, 4), st.integers(0, 2**32), st.sampled_from([1e-6, 0.01, 0.05, 0.2, 1.0]))
def test_floor_is_the_exact_mixture_and_its_draw(case: Any, extra: int, seed: int, share: float) -> None:
    """probabilities == f + (1 - K f) p bit for bit (p the unfloored distribution); the arm is the
    floor's uniform one iff u_coin < K f, else the rule's choice on the rescaled u_coin."""
    cfg, _, hist = case
    k = cfg.n_arms
    f = share / k
    day = len(hist[0][0]) + extra
    policy, state, bare, u_coin, u_pick, u_draw = _decide(_with_floor(cfg, 0.0), hist, day, seed)
    floored = Policy(_with_floor(cfg, f))
    d = floored.decide(state, day, u_coin, u_pick, u_draw)
    kf = k * f
    assert d.probabilities.tobytes() == (f + (1.0 - kf) * bare.probabilities).tobytes()
    hit = u_coin < kf
    uniform = np.minimum((u_pick * k).astype(np.int64), k - 1)
    assert np.array_equal(d.arms[hit], uniform[hit])
    assert np.all(d.reason[hit] == REASONS.index("floor"))
    if kf < 1.0:
        rescaled = (u_coin - kf) / (1.0 - kf)
        rule = policy.decide(state, day, rescaled, u_pick, u_draw)
        assert np.array_equal(d.arms[~hit], rule.arms[~hit])
        assert np.array_equal(d.reason[~hit], rule.reason[~hit])
    assert np.array_equal(d.forced, bare.forced)


def test_floor_gives_every_arm_a_chance_under_ucb() -> None:
    """UCB1 with a floor: the non-maximising arms have probability f, the maximiser 1 - (K-1) f."""
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "ucb1", "c": 1.0}, min_propensity=0.05)
    policy = Policy(cfg)
    state = policy.fold(np.array([[0, 1, 2, 2]]), np.array([[1.0, 2.0, 30.0, 31.0]]), np.ones((1, 4), bool))
    d = policy.decide(state, 5, np.array([0.5]), np.array([0.5]))
    assert d.probabilities[0].tolist() == pytest.approx([0.05, 0.05, 0.9], abs=1e-15)
    assert math.fsum(d.probabilities[0]) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("bad", [0.34, -0.01, float("nan"), float("inf"), "0.1", True, None])
def test_invalid_floor_names_the_field(bad: Any) -> None:
    with pytest.raises(pydantic.ValidationError) as err:
        BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy={"kind": "ucbt"}, min_propensity=bad)
    assert any(e["loc"] == ("min_propensity",) for e in err.value.errors())


def test_floor_bounds_and_frozen() -> None:
    top = BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy={"kind": "ucbt"}, min_propensity=1 / 3)
    assert top.min_propensity == 1 / 3
    assert BanditConfig(arm_values=(0.0, 1.0), strategy={"kind": "ucbt"}).min_propensity == 0.0
    with pytest.raises(pydantic.ValidationError):
        top.min_propensity = 0.1  # type: ignore[misc]
