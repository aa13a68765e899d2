"""Unavailable arms and the fallback in the core (``available=`` of ``Policy.decide`` / ``decide_one``).

A row decided among fewer arms gives the others probability 0, applies the floor among its
available arms, and is the policy's rule on the sub-problem of those arms; the single-player
path equals its batch row bit for bit, and a mask of every arm changes nothing. A rule that
cannot compute answers the fallback: uniform over the available arms, reason ``fallback``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.bandit import BanditConfig, Policy, player_key, player_keys
from app.bandit.policy import FALLBACK, RESTRICTED_SUFFIX, reason_name
from tests.core.test_single_player import _batch, _bits, cases


def _masks(draw: st.DrawFn, n_rows: int, k: int) -> list[list[bool]]:
    out = []
    for _ in range(n_rows):
        mask = draw(st.lists(st.booleans(), min_size=k, max_size=k))
        if not any(mask):
            mask[draw(st.integers(0, k - 1))] = True
        out.append(mask)
    return out


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=40), st.integers(1, 3), st.data())
def test_restricted_single_player_equals_batch_row(case: Any, extra_days: int, data: st.DataObject) -> None:
    cfg, _, hist = case
    policy = Policy(cfg)
    k = cfg.n_arms
    masks = _masks(data.draw, len(hist), k)
    arms, rewards, observed = _batch(hist)
    day = arms.shape[1] + extra_days
    ids = [f"p{i}" for i in range(len(hist))]
    d = policy.decide(policy.fold(arms, rewards, observed), day, *policy.draws(player_keys(5, ids), day),
                      available=np.array(masks))
    assert d.probabilities is not None and d.propensity is not None
    for j, mask in enumerate(masks):
        got = policy.decide_one(policy.fold_one(*hist[j]), day, *policy.draws_one(player_key(5, ids[j]), day),
                                available=mask)
        assert (got.arm, _bits(got.propensity), got.forced) == (int(d.arms[j]), d.propensity[j].tobytes(),
                                                                bool(d.forced[j]))
        assert _bits(got.probabilities) == d.probabilities[j].tobytes()
        assert got.reason == reason_name(int(d.reason[j]), not all(mask))
        assert mask[got.arm]
        p = np.array(got.probabilities)
        assert (p[~np.array(mask)] == 0.0).all()
        assert math.isclose(p.sum(), 1.0, rel_tol=1e-9)
        m = sum(mask)
        assert (p[np.array(mask)] >= min(cfg.min_propensity, 1.0 / m) * (1 - 1e-12)).all()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=30), st.integers(1, 3))
def test_every_arm_available_changes_nothing(case: Any, extra_days: int) -> None:
    cfg, player, hist = case
    policy = Policy(cfg)
    arms, rewards, observed = _batch(hist)
    day = arms.shape[1] + extra_days
    state = policy.fold(arms, rewards, observed)
    draws = policy.draws(player_keys(3, [str(i) for i in range(len(hist))]), day)
    plain = policy.decide(state, day, *draws)
    full = policy.decide(state, day, *draws, available=np.ones((len(hist), cfg.n_arms), dtype=bool))
    assert plain.arms.tobytes() == full.arms.tobytes() and plain.reason.tobytes() == full.reason.tobytes()
    assert plain.probabilities is not None and full.probabilities is not None
    assert plain.probabilities.tobytes() == full.probabilities.tobytes()
    one = policy.fold_one(*hist[player])
    u = policy.draws_one(player_key(3, str(player)), day)
    assert policy.decide_one(one, day, *u) == policy.decide_one(one, day, *u, available=[True] * cfg.n_arms)


@pytest.mark.parametrize("strategy", [{"kind": "egreedy", "epsilon": 0.2}, {"kind": "ucb1"}, {"kind": "ucbt"},
                                      {"kind": "thompson"}])
def test_a_restricted_decision_is_the_rule_on_the_available_arms(strategy: dict[str, Any]) -> None:
    """With the mean oracle, the arms' estimates are separate: deciding among arms {0, 2} of three
    is deciding with a two-arm config of those arms on the history of those arms only."""
    full = BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy=strategy, oracle={"kind": "mean"},
                        min_propensity=0.05)
    sub = BanditConfig(arm_values=(0.0, 2.0), strategy=strategy, oracle={"kind": "mean"}, min_propensity=0.05)
    rng = np.random.default_rng(4)
    arms = rng.integers(0, 3, 30)
    rewards = rng.integers(0, 9000, 30).astype(float)
    keep = arms != 1
    p_full, p_sub = Policy(full), Policy(sub)
    state_full = p_full.fold_one(arms.tolist(), rewards.tolist(), [True] * 30)
    state_sub = p_sub.fold_one([0 if a == 0 else 1 for a in arms[keep]], rewards[keep].tolist(),
                               [True] * int(keep.sum()))
    for day in range(31, 61):
        u_coin, u_pick, u_draw = p_full.draws_one(player_key(1, "x"), day)
        got = p_full.decide_one(state_full, day, u_coin, u_pick, u_draw, available=[True, False, True])
        want = p_sub.decide_one(state_sub, day, u_coin, u_pick, None if u_draw is None else [u_draw[0], u_draw[2]])
        assert got.arm == (0, 2)[want.arm]
        assert got.probabilities == (want.probabilities[0], 0.0, want.probabilities[1])
        assert got.reason == want.reason + RESTRICTED_SUFFIX


def test_one_available_arm_is_chosen_with_probability_one() -> None:
    policy = Policy(BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy={"kind": "ucbt"}, oracle={"kind": "mean"},
                                 min_propensity=1.0 / 3))
    state = policy.fold_one([0, 1, 2], [1.0, 2.0, 3.0], [True] * 3)
    d = policy.decide_one(state, 4, *policy.draws_one(1, 4), available=[False, True, False])
    assert (d.arm, d.probabilities, d.propensity) == (1, (0.0, 1.0, 0.0), 1.0)


def test_a_floor_above_one_over_the_available_arms_is_lowered_to_it() -> None:
    """A floor f > 1/m (only a config that skips validation has one: validated f <= 1/K <= 1/m)
    becomes 1/m: every available arm 1/m."""
    cfg = BanditConfig(arm_values=(0.0, 1.0, 2.0, 3.0), strategy={"kind": "egreedy"}, oracle={"kind": "mean"})
    cfg = cfg.model_copy(update={"min_propensity": 0.4})
    policy = Policy(cfg)
    state = policy.fold_one([0, 1, 2, 3] * 3, [float(i) for i in range(12)], [True] * 12)
    d = policy.decide_one(state, 13, *policy.draws_one(9, 13), available=[True, True, False, True])
    assert d.probabilities == (1 / 3, 1 / 3, 0.0, 1 / 3)


def test_a_row_without_available_arms_is_refused() -> None:
    policy = Policy(BanditConfig(arm_values=(0.0, 1.0), strategy={"kind": "egreedy"}, oracle={"kind": "mean"}))
    with pytest.raises(ValueError, match="available"):
        policy.decide(policy.init(2), 1, np.zeros(2), np.zeros(2), available=np.array([[True, False], [False, False]]))
    with pytest.raises(ValueError, match="available"):
        policy.decide_one(policy.fold_one([], [], []), 1, 0.5, 0.5, available=[False, False])


@pytest.mark.parametrize("strategy", [{"kind": "egreedy"}, {"kind": "ucb1"}, {"kind": "ucbt"}, {"kind": "thompson"}])
@pytest.mark.parametrize("available", [None, [True, False, True]])
def test_a_non_finite_estimate_answers_the_fallback(strategy: dict[str, Any], available: list[bool] | None) -> None:
    """A reward the oracle cannot fold finitely (an infinite sum) makes the rule's distribution
    non-finite: both paths answer the fallback, uniform over the available arms."""
    policy = Policy(BanditConfig(arm_values=(0.0, 1.0, 2.0), strategy=strategy, oracle={"kind": "mean"}))
    hist = ([0, 1, 2, 0, 1, 2], [math.inf, -math.inf, 1.0, math.inf, 2.0, 3.0], [True] * 6)
    mask = None if available is None else np.array([available])
    d = policy.decide(policy.fold(*(np.array([h]) for h in hist)), 7, *policy.draws(player_keys(2, ["p"]), 7),
                      available=mask)
    one = policy.decide_one(policy.fold_one(*hist), 7, *policy.draws_one(player_key(2, "p"), 7), available=available)
    m = 3 if available is None else 2
    assert int(d.reason[0]) == FALLBACK
    assert one.reason == reason_name(FALLBACK, available is not None)
    assert d.probabilities is not None
    assert one.probabilities == tuple(d.probabilities[0].tolist())
    assert sorted(set(one.probabilities)) == ([1 / m] if m == 3 else [0.0, 0.5])
    assert one.arm == int(d.arms[0]) and one.propensity == 1 / m


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(cases(max_t=30), st.data())
def test_rows_on_their_own_study_days_decide_as_each_day_alone(case: Any, data: st.DataObject) -> None:
    """A batch whose rows are on different study days (rolling enrollment): each row's decision
    is the single-player path's on its own day, bit for bit, also among available arms."""
    cfg, _, hist = case
    policy = Policy(cfg)
    arms, rewards, observed = _batch(hist)
    n, k = len(hist), cfg.n_arms
    days = np.array([arms.shape[1] + data.draw(st.integers(1, 4)) for _ in range(n)], dtype=np.int64)
    masks = _masks(data.draw, n, k) if data.draw(st.booleans()) else None
    ids = [f"p{i}" for i in range(n)]
    keys = player_keys(7, ids)
    per_row = [policy.draws(keys[j:j + 1], int(days[j])) for j in range(n)]
    u_coin, u_pick = (np.concatenate([u[i] for u in per_row]) for i in (0, 1))
    u_draw = np.concatenate([u[2] for u in per_row]) if policy.samples else None
    d = policy.decide(policy.fold(arms, rewards, observed), days, u_coin, u_pick, u_draw,
                      available=None if masks is None else np.array(masks))
    assert d.probabilities is not None and d.propensity is not None
    for j in range(n):
        got = policy.decide_one(policy.fold_one(*hist[j]), int(days[j]), *policy.draws_one(player_key(7, ids[j]),
                                                                                           int(days[j])),
                                available=None if masks is None else masks[j])
        assert (got.arm, _bits(got.propensity), got.forced) == (int(d.arms[j]), d.propensity[j].tobytes(),
                                                                bool(d.forced[j]))
        assert _bits(got.probabilities) == d.probabilities[j].tobytes()
