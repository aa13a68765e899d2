"""Rolling enrollment in the engine's cohort mode (``enroll_days``): players start on days spread
over a window, the prior is refitted on calendar days from every player with data."""

from __future__ import annotations

import numpy as np
import pytest

from app.bandit import BanditConfig, Policy, fit_prior, player_key
from sim.engine import Cell, enrollment_starts, run, trajectories
from sim.experiments import cell, simulator

SIM = simulator("stationary", heterogeneity=0.2)
EFFECTS = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "kg"}, forced_pulls=0,
                       pooling={"kind": "empirical_bayes", "model": "effects"})
LEVELS = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "thompson"},
                      pooling={"kind": "empirical_bayes"})


def test_starts_spread_each_cohort_evenly_over_the_window() -> None:
    starts = enrollment_starts(200, 100, 8)
    assert starts.tolist() == (np.arange(100) * 8 // 100).tolist() * 2
    assert np.bincount(starts[:100]).tolist() == [13, 12, 13, 12, 13, 12, 13, 12]
    assert enrollment_starts(50, 50, 1).tolist() == [0] * 50


def test_unpooled_cells_decide_alike_whatever_the_enrollment() -> None:
    """A player learning alone decides on its own study days: when it starts changes nothing."""
    cells = [cell("ucbt", SIM, False), cell("thompson", SIM, False)]
    together = run(cells, 3, 400, cohort=100, keep_arms=True)
    rolling = run(cells, 3, 400, cohort=100, keep_arms=True, enroll_days=30)
    for a, b in zip(together, rolling, strict=True):
        assert a.arms is not None and b.arms is not None and a.arms.tobytes() == b.arms.tobytes()
        assert (a.overall, a.overall_se, a.last7) == (b.overall, b.overall_se, b.last7)


REG = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "kg"}, forced_pulls=0,
                   oracle={"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3},
                   pooling={"kind": "empirical_bayes", "coefficients": "identified"})


RESID = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy={"kind": "kg", "pulls": 8, "pilot_day": 2}, forced_pulls=0,
                     oracle={"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3,
                             "padding": "skip", "reference_arm": 2},
                     pooling={"kind": "empirical_bayes", "coefficients": "residuals"})


@pytest.mark.slow
@pytest.mark.parametrize("config", [EFFECTS, LEVELS, REG, RESID],
                         ids=["kg-effects", "thompson-levels", "kg-reg-indicator", "kgm-reg-resid"])
def test_each_decision_uses_the_prior_of_everyone_with_data_the_day_before(config: BanditConfig) -> None:
    """Player i (start s_i) decides on calendar day c (study day c - s_i) with fit_prior of every
    cohort player's log up to the end of day c - 1, as the service's daily snapshot would hold it,
    and with its own log so far: the single-player path gives the engine's arm and probabilities."""
    c = Cell("x", SIM, config)
    n, window = 30, 10
    ids = np.arange(60, 60 + n)
    tr = trajectories(c, 5, ids, cohort=n, enroll_days=window)
    starts = enrollment_starts(n, n, window)
    policy = Policy(config)
    h = SIM.horizon
    pooled = 0
    for day in range(1, int(starts.max()) + h + 1):
        done = np.clip(day - 1 - starts, 0, h)
        observed = np.arange(h)[None, :] < done[:, None]
        prior = fit_prior(config, policy.fold(tr.arms, tr.rewards, observed))
        for i in np.flatnonzero((day - starts >= 1) & (day - starts <= h)):
            t = int(day - starts[i])
            state = policy.fold_one(tr.arms[i, : t - 1].tolist(), tr.rewards[i, : t - 1].tolist(), [True] * (t - 1))
            d = policy.decide_one(state, t, *policy.draws_one(player_key(5, str(ids[i])), t), prior=prior)
            assert d.arm == tr.arms[i, t - 1], (day, i)
            assert d.probabilities == tuple(tr.probabilities[i, t - 1].tolist()), (day, i)
            pooled += prior is not None
    assert pooled > n * (h - 5)


def test_rolling_enrollment_needs_cohort_mode() -> None:
    with pytest.raises(ValueError, match="cohort mode"):
        run([cell("ucbt", SIM, False)], 0, 100, enroll_days=5)
    with pytest.raises(ValueError, match="cohort mode"):
        trajectories(cell("ucbt", SIM, False), 0, np.arange(10), enroll_days=5)
