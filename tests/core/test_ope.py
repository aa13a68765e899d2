"""Off-policy estimators: hand-computed cases, support, and the target's view from the core."""

import math

import numpy as np
import pytest
from scipy import stats

from app.bandit import BanditConfig, EGreedyConfig, MeanOracleConfig, Policy, ThompsonConfig, UCB1Config
from app.bandit.ope import LoggedDecisions, TargetView, evaluate, player_sums, summarise, target_view

# Two players, two days, two arms. Logged: arms, rewards, logging distributions.
ARMS = np.array([[0, 1], [1, 0]])
REWARDS = np.array([[10.0, 20.0], [30.0, 40.0]])
LOGGING = np.array([[[0.5, 0.5], [0.8, 0.2]], [[0.5, 0.5], [0.25, 0.75]]])
PROPENSITY = np.array([[0.5, 0.2], [0.5, 0.25]])
# The target's distributions and direct model at each of the four decisions.
TARGET = np.array([[[1.0, 0.0], [0.5, 0.5]], [[0.2, 0.8], [1.0, 0.0]]])
MODEL = np.array([[[5.0, 5.0], [10.0, 15.0]], [[5.0, 5.0], [30.0, 30.0]]])


def _log(observed: np.ndarray | None = None, logging: np.ndarray = LOGGING) -> LoggedDecisions:
    obs = np.ones((2, 2), dtype=bool) if observed is None else observed
    return LoggedDecisions(ARMS, REWARDS, obs, PROPENSITY, logging)


def test_hand_computed_estimates_and_clustered_errors() -> None:
    ev = summarise(player_sums(_log(), TargetView(TARGET, MODEL)))
    # weights: 1/0.5 = 2, 0.5/0.2 = 2.5, 0.8/0.5 = 1.6, 1/0.25 = 4; w R: 20, 50, 48, 160.
    assert (ev.decisions, ev.players, ev.unsupported_share) == (4, 2, 0.0)
    assert ev.ips is not None and ev.snips is not None and ev.dr is not None and ev.dm is not None
    assert ev.ips.estimate == pytest.approx(278 / 4)
    assert ev.snips.estimate == pytest.approx(278 / 10.1)
    # Textbook DR terms: 5 + 2 (10 - 5), 12.5 + 2.5 (20 - 15), 5 + 1.6 (30 - 5), 30 + 4 (40 - 30).
    classic = summarise(player_sums(_log(), TargetView(TARGET, MODEL)), dr="classic").dr
    assert classic is not None and classic.estimate == pytest.approx((15 + 25 + 45 + 70) / 4)
    # The default DR's coefficients are cross-fitted: with two players each is fitted on the
    # other player alone, whose residual around its own ratio is 0, so they are 0 and DR is IPS.
    assert ev.dr.estimate == pytest.approx(ev.ips.estimate) and ev.dr.se == pytest.approx(ev.ips.se)
    assert ev.dm.estimate == pytest.approx((5 + 12.5 + 5 + 30) / 4)
    assert ev.logged is not None and ev.logged.estimate == pytest.approx(25.0)
    # IPS per player: 70 and 208 over 2 decisions each; residuals -+69; G/(G-1) = 2.
    assert ev.ips.se == pytest.approx(math.sqrt(2 * 2 * 69**2) / 4)
    # SNIPS: residuals of the per-player totals w R - V w, over sum w.
    v = 278 / 10.1
    r0, r1 = 70 - v * 4.5, 208 - v * 5.6
    assert ev.snips.se == pytest.approx(math.sqrt(2 * (r0**2 + r1**2)) / 10.1)
    crit = stats.t.ppf(0.975, 1)
    assert ev.ips.ci95 == pytest.approx((69.5 - crit * ev.ips.se, 69.5 + crit * ev.ips.se))
    assert ev.ess == pytest.approx(10.1**2 / (4 + 6.25 + 2.56 + 16))


def test_unsupported_arm_makes_ips_type_estimates_not_identifiable() -> None:
    logging = LOGGING.copy()
    logging[1, 0] = [0.0, 1.0]  # player 1, day 1: arm 0 had no logging probability
    ev = summarise(player_sums(_log(logging=logging), TargetView(TARGET, MODEL)))  # target gives it 0.2
    assert ev.unsupported_share == pytest.approx(0.25)
    assert (ev.ips, ev.snips, ev.dr) == (None, None, None)
    assert not ev.identifiable
    assert ev.dm is not None and ev.dm.estimate == pytest.approx((5 + 12.5 + 5 + 30) / 4)


def test_unknown_logging_distribution_counts_as_unsupported() -> None:
    logging = LOGGING.copy()
    logging[0, 1] = np.nan
    ev = summarise(player_sums(_log(logging=logging), TargetView(TARGET, MODEL)))
    assert ev.unsupported_share == pytest.approx(0.25) and ev.ips is None


def test_missing_rewards_are_not_evaluated() -> None:
    observed = np.array([[True, False], [True, True]])
    ev = summarise(player_sums(_log(observed), TargetView(TARGET, MODEL)))
    assert ev.decisions == 3 and ev.ips is not None
    assert ev.ips.estimate == pytest.approx((20 + 48 + 160) / 3)


def test_no_rewarded_decision_gives_no_estimates() -> None:
    ev = summarise(player_sums(_log(np.zeros((2, 2), dtype=bool)), TargetView(TARGET, MODEL)))
    assert (ev.decisions, ev.players, ev.logged, ev.ips, ev.dr, ev.unsupported_share) == (0, 0, None, None, None, None)


def test_one_player_has_no_standard_error() -> None:
    ev = summarise(player_sums(_log(), TargetView(TARGET, MODEL)).take(slice(0, 1)))
    assert ev.ips is not None and ev.ips.estimate == pytest.approx(35.0) and math.isnan(ev.ips.se)


def _random_log(config: BanditConfig, n: int, horizon: int, seed: int) -> LoggedDecisions:
    rng = np.random.default_rng(seed)
    k = config.n_arms
    arms = rng.integers(0, k, (n, horizon))
    probabilities = np.full((n, horizon, k), 1.0 / k)
    return LoggedDecisions(arms, rng.integers(0, 20_000, (n, horizon)).astype(float),
                           rng.random((n, horizon)) < 0.8, np.full((n, horizon), 1.0 / k), probabilities)


@pytest.mark.parametrize("strategy", [UCB1Config(c=2000.0), EGreedyConfig(epsilon=0.2), ThompsonConfig()])
def test_target_view_is_the_core_decision_on_each_folded_history(
    strategy: UCB1Config | EGreedyConfig | ThompsonConfig,
) -> None:
    config = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=strategy, oracle=MeanOracleConfig(),
                          forced_pulls=2, min_propensity=0.02)
    log = _random_log(config, 50, 12, 1)
    view = target_view(config, log)
    policy = Policy(config)
    for t in (0, 1, 5, 11):
        state = policy.fold(log.arms[:, :t], log.rewards[:, :t], log.observed[:, :t])
        u = np.random.default_rng(t).random((50, 3))  # the distribution does not depend on the draws
        np.testing.assert_array_equal(view.probabilities[:, t],
                                      policy.decide(state, t + 1, u[:, 0], u[:, 1], u).probabilities)
        value = policy.oracle.estimate(state).value
        finite = np.isfinite(value)
        np.testing.assert_array_equal(view.model[:, t][finite], value[finite])
        assert np.isfinite(view.model[:, t]).all()


def test_direct_model_falls_back_to_the_players_mean_then_the_pooled_mean() -> None:
    config = BanditConfig(arm_values=(-0.2, 0.0), strategy=EGreedyConfig(epsilon=0.1))
    arms = np.array([[0, 0, 1]])
    rewards = np.array([[100.0, 300.0, 50.0]])
    observed = np.array([[False, True, True]])
    log = LoggedDecisions(arms, rewards, observed, np.full((1, 3), 0.5), np.full((1, 3, 2), 0.5))
    view = target_view(config, log)
    pooled = (300.0 + 50.0) / 2  # the evaluated decisions' mean reward
    np.testing.assert_array_equal(view.model[0], [[pooled, pooled], [pooled, pooled], [300.0, 300.0]])
    assert target_view(config, log, np.array([7.0])).model[0, 0].tolist() == [7.0, 7.0]


def test_evaluate_rejects_a_log_of_another_arm_count() -> None:
    config = BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=EGreedyConfig(epsilon=0.1))
    with pytest.raises(ValueError, match="arms"):
        evaluate(_log(), config)
    with pytest.raises(ValueError, match="shape"):
        LoggedDecisions(ARMS, REWARDS[:, :1], np.ones((2, 2), dtype=bool), PROPENSITY, LOGGING)
