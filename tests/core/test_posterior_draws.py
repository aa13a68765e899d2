"""Thompson sampling's draw: posterior uniforms, the t quantile, and the arm of the largest draw.

The arm is chosen by drawing every arm's mean from its posterior (``Policy.draws`` gives the
uniforms) and taking the largest; the logged probabilities are the exact P(largest draw). These
tests pin the pieces: the uniforms (batch == single player, in (0, 1)), the quantile (against
scipy's t distribution), the frequencies of the chosen arm against the exact probabilities, and
that asking ``decide`` not to compute probabilities changes no arm.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import special, stats

from app.bandit import (
    BanditConfig,
    Policy,
    player_key,
    player_keys,
    posterior_uniform_list,
    posterior_uniforms,
)
from app.bandit.config import ThompsonConfig
from app.bandit.estimates import Estimate
from app.bandit.rng import decision_uniforms
from app.bandit.thompson import Thompson, independent_t, t_quantile
from tests.core.test_single_player import _batch, cases

DOFS = [1, 2, 3, 4, 7, 12, 30, 69, 200, 999, 100_000]


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**63 - 1), st.lists(st.text(max_size=8), min_size=1, max_size=4), st.integers(0, 10**6),
       st.integers(1, 64))
def test_posterior_uniforms_batch_equals_single_player(seed: int, ids: list[str], day: int, k: int) -> None:
    keys = player_keys(seed, ids)
    batch = posterior_uniforms(keys, day, k)
    assert batch.shape == (len(ids), k)
    assert np.all((batch > 0.0) & (batch < 1.0) & (batch != 0.5))
    for i, pid in enumerate(ids):
        one = posterior_uniform_list(player_key(seed, pid), day, k)
        assert np.array(one).tobytes() == batch[i].tobytes()


def test_posterior_uniforms_are_uniform_and_independent_of_the_decision_uniforms() -> None:
    keys = player_keys(5, [str(i) for i in range(200_000)])
    u = posterior_uniforms(keys, 3, 4)
    u_coin, u_pick = decision_uniforms(keys, 3)
    for a in range(4):
        assert stats.kstest(u[:, a], "uniform").pvalue > 1e-4
    columns = np.column_stack([u, u_coin, u_pick])
    corr = np.corrcoef(columns, rowvar=False)
    assert np.abs(corr - np.eye(6)).max() < 0.02  # 200k draws: |r| of independent columns ~ 0.002
    assert not np.array_equal(posterior_uniforms(keys, 4, 4), u)  # another day, other draws


@pytest.mark.parametrize("dof", DOFS)
def test_t_quantile_inverts_the_t_cdf(dof: int) -> None:
    rng = np.random.default_rng(dof)
    x = rng.integers(0, 2**32, 200_000)
    edges = np.arange(2000, dtype=np.float64)
    u = np.concatenate([(x + 0.5) * 2.0**-32, (edges + 0.5) * 2.0**-32, 1.0 - (edges + 0.5) * 2.0**-32, [0.5]])
    z = t_quantile(u, np.full(u.shape, dof, dtype=np.int64))
    assert np.all(np.abs(special.stdtr(dof, z) - u) <= 2e-9)  # the draw's distribution is the t's
    exact = special.stdtrit(dof, u)
    assert np.all(np.abs(z - exact) <= 1e-7 * np.maximum(np.abs(exact), 1e-3))
    order = np.argsort(u)
    assert np.all(np.diff(z[order]) >= 0)  # monotone
    np.testing.assert_array_equal(t_quantile(1.0 - u[:-1], np.full(u.size - 1, dof, dtype=np.int64)), -z[:-1])


def test_t_quantile_of_a_row_does_not_depend_on_its_batch() -> None:
    rng = np.random.default_rng(1)
    u = (rng.integers(0, 2**32, (500, 3)) + 0.5) * 2.0**-32
    dof = rng.integers(1, 80, (500, 3))
    whole = t_quantile(u, dof)
    for i in (0, 17, 499):
        assert t_quantile(u[i : i + 1], dof[i : i + 1]).tobytes() == whole[i : i + 1].tobytes()


STATES = [
    ((7000.0, 7400.0, 7600.0), (300.0, 500.0, 250.0), (3, 5, 2)),
    ((7000.0, 7000.0, 7100.0), (50.0, 400.0, 80.0), (1, 20, 60)),  # a Cauchy arm
    ((5.0, 5.5, 4.0), (0.2, 0.9, 0.05), (40, 2, 8)),
]


@pytest.mark.parametrize("state", STATES)
def test_largest_posterior_draw_has_the_exact_probabilities(state: tuple[Any, Any, Any]) -> None:
    """10^6 draws of the same posterior with independent uniforms: the chosen arms' counts fit
    P(largest draw) of ``independent_t`` (chi-square), and reject a distribution 0.005 away."""
    value, stderr, dof = (np.array(x) for x in state)
    n = 1_000_000
    est = Estimate(np.tile(value, (n, 1)), np.tile(stderr, (n, 1)), np.tile(dof, (n, 1)), np.tile(dof + 1, (n, 1)))
    rng = np.random.default_rng(42)
    u_draw = (rng.integers(0, 2**32, (n, 3)) + 0.5) * 2.0**-32
    u_pick = rng.random(n)
    arms = Thompson(ThompsonConfig()).choose(est, (-0.2, -0.1, 0.0), u_draw, u_pick)
    p = independent_t(value[None, :], stderr[None, :], dof[None, :])[0]
    counts = np.bincount(arms, minlength=3)
    live = p > 1e-9
    assert stats.chisquare(counts[live], n * p[live] / p[live].sum()).pvalue > 1e-4, (counts, n * p)
    i = int(np.argmax(p))
    j = int(np.argmin(np.where(live, p, np.inf)))
    if p[j] > 0.01:
        q = p.copy()
        q[i], q[j] = q[i] - 0.005, q[j] + 0.005
        assert stats.chisquare(counts[live], n * q[live] / q[live].sum()).pvalue < 1e-4


def test_point_masses_tie_uniformly() -> None:
    """Zero standard errors and equal means: the draws tie and u_pick shares the arms."""
    n = 30_000
    est = Estimate(np.tile([3.0, 3.0, 1.0], (n, 1)), np.zeros((n, 3)), np.full((n, 3), 4), np.full((n, 3), 5))
    rng = np.random.default_rng(3)
    arms = Thompson(ThompsonConfig()).choose(est, (-0.2, -0.1, 0.0), rng.random((n, 3)) * 0.999 + 5e-4,
                                             rng.random(n))
    counts = np.bincount(arms, minlength=3)
    assert counts[2] == 0
    assert stats.chisquare(counts[:2]).pvalue > 1e-4


SETTINGS = settings(max_examples=80, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.slow
@SETTINGS
@given(cases(), st.integers(1, 4), st.integers(0, 2**32))
def test_skipping_probabilities_changes_no_arm(case: Any, extra: int, seed: int) -> None:
    cfg, _, hist = case
    policy = Policy(cfg)
    state = policy.fold(*_batch(hist))
    day = len(hist[0][0]) + extra
    draws = policy.draws(player_keys(seed, [str(i) for i in range(len(hist))]), day)
    full = policy.decide(state, day, *draws)
    bare = policy.decide(state, day, *draws, with_probabilities=False)
    assert bare.probabilities is None and bare.propensity is None
    assert full.probabilities is not None
    assert full.arms.tobytes() == bare.arms.tobytes()
    assert full.reason.tobytes() == bare.reason.tobytes()
    assert full.forced.tobytes() == bare.forced.tobytes()


def test_a_sampling_strategy_needs_its_posterior_uniforms() -> None:
    cfg = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "thompson"})
    policy = Policy(cfg)
    assert policy.samples
    state = policy.fold(np.zeros((1, 0), np.int64), np.zeros((1, 0)), np.zeros((1, 0), bool))
    with pytest.raises(ValueError, match="u_draw"):
        policy.decide(state, 1, np.array([0.3]), np.array([0.3]))
    with pytest.raises(ValueError, match="u_draw"):
        policy.decide_one(policy.fold_one([], [], []), 1, 0.3, 0.3)
    assert not Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "ucb1"})).samples
