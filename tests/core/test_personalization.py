"""Personalization: the "effects" and "arms" pooling models and the knowledge gradient."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pydantic
import pytest
from scipy import stats

from app.bandit import (
    BanditConfig,
    Estimate,
    KnowledgeGradient,
    KnowledgeGradientConfig,
    Policy,
    Prior,
    PriorBatch,
    fit_prior,
    fit_priors,
    player_keys,
)
from app.bandit.pooling import posterior
from tests.core.test_pooling import _permute, _players

ARMS = (-0.2, -0.1, 0.0)
MODELS = ["effects", "arms"]


def _config(model: str, strategy: dict[str, Any] | None = None, **kw: Any) -> BanditConfig:
    return BanditConfig(arm_values=ARMS, strategy=strategy or {"kind": "kg"}, forced_pulls=0,
                        pooling={"kind": "empirical_bayes", "model": model}, **kw)


def _population(seed: int, n: int, t: int, level_sd: float, effect_sd: float, noise_sd: float) -> tuple[Any, ...]:
    """Players who pull uniformly random arms: y = m_a + alpha_i + d_ia + e (normal parts)."""
    rng = np.random.default_rng(seed)
    m = np.array([7000.0, 8000.0, 9000.0])
    arms = rng.integers(0, 3, (n, t))
    level = rng.normal(0.0, level_sd, (n, 1))
    effect = rng.normal(0.0, effect_sd, (n, 3))
    y = m[arms] + level + np.take_along_axis(effect, arms, axis=1) + rng.normal(0.0, noise_sd, (n, t))
    return arms, y, np.ones((n, t), dtype=bool)


@pytest.mark.parametrize("model", MODELS)
def test_prior_round_trips_and_does_not_depend_on_the_order_of_players(model: str) -> None:
    cfg = _config(model)
    state = Policy(cfg).fold(*_players(3, 200, 20, spread=0.2))
    prior = fit_prior(cfg, state)
    assert prior is not None and prior.params["model"] == model
    assert Prior.from_json(prior.to_json()) == prior
    perm = np.random.default_rng(0).permutation(200)
    again = fit_prior(cfg, _permute(state, perm))
    assert again is not None and again.to_json() == prior.to_json()
    groups = fit_priors(cfg, state, 50)
    for g, p in enumerate(groups):
        alone = fit_prior(cfg, _permute(state, np.arange(g * 50, (g + 1) * 50)))
        assert p is not None and alone is not None and p.to_json() == alone.to_json()


def test_effects_prior_recovers_the_level_and_arm_effect_variances() -> None:
    cfg = _config("effects")
    prior = fit_prior(cfg, Policy(cfg).fold(*_population(1, 4000, 30, 1500.0, 1000.0, 3000.0)))
    assert prior is not None
    p = prior.params
    assert math.sqrt(p["level_var"]) == pytest.approx(1500.0, rel=0.1)
    assert math.sqrt(p["tau2"][0]) == pytest.approx(1000.0, rel=0.15)
    assert p["tau2"] == [p["tau2"][0]] * 3
    assert [math.sqrt(s) for s in p["sigma2"]] == pytest.approx([3000.0] * 3, rel=0.03)
    assert p["mean"] == pytest.approx([7000.0, 8000.0, 9000.0], abs=120.0)


def test_arms_model_reads_the_whole_spread_as_arm_effects() -> None:
    data = _population(2, 3000, 30, 0.0, 1000.0, 3000.0)
    arms_prior = fit_prior(_config("arms"), Policy(_config("arms")).fold(*data))
    effects_prior = fit_prior(_config("effects"), Policy(_config("effects")).fold(*data))
    assert arms_prior is not None and effects_prior is not None
    assert arms_prior.params["level_var"] == 0.0
    assert math.sqrt(arms_prior.params["tau2"][0]) == pytest.approx(1000.0, rel=0.15)
    # without levels in the data, the effects model finds (nearly) none either
    assert effects_prior.params["level_var"] < 0.1 * arms_prior.params["tau2"][0]


def test_the_effects_prior_exists_from_the_second_day() -> None:
    """After one day (one pull per player) nothing is known of the within-player variance: the
    "levels" model makes no prior, the effects model one with the single observations' spread."""
    rng = np.random.default_rng(4)
    arms = rng.integers(0, 3, (300, 1))
    rewards = np.rint(rng.gamma(2.8, 3100.0, (300, 1)) * (1.0 + np.array(ARMS)[arms]))
    observed = np.ones((300, 1), dtype=bool)
    levels = BanditConfig(arm_values=ARMS, strategy={"kind": "kg"}, pooling={"kind": "empirical_bayes"})
    assert fit_prior(levels, Policy(levels).fold(arms, rewards, observed)) is None
    prior = fit_prior(_config("effects"), Policy(_config("effects")).fold(arms, rewards, observed))
    assert prior is not None
    spread = np.var(rewards[:, 0] - np.array([rewards[arms[:, 0] == a].mean() for a in range(3)])[arms[:, 0]],
                    ddof=3)
    assert prior.params["sigma2"] == pytest.approx([spread] * 3, rel=1e-9)
    assert prior.params["tau2"] == [0.0] * 3 and prior.params["level_var"] == 0.0


def _prior(model: str, level_var: float) -> Prior:
    return Prior({"oracle": "mean", "model": model, "mean": [7000.0, 8000.0, 9000.0], "tau2": [1e6] * 3,
                  "level_var": level_var, "mean_var": [1e4] * 3, "sigma2": [9e6, 16e6, 25e6],
                  "players": [40, 50, 60]}, 60, 1000)


def test_posterior_by_hand() -> None:
    """One player: 4 pulls of B averaging 7000, 9 of C averaging 9600 (A never)."""
    cfg = _config("effects")
    policy = Policy(cfg)
    state = policy.fold(np.array([[1] * 4 + [2] * 9]), np.array([[7000.0] * 4 + [9600.0] * 9]),
                        np.ones((1, 13), dtype=bool))
    tau2, lv = 1e6, 2.25e6
    w = [0.0, 1 / (tau2 + 16e6 / 4), 1 / (tau2 + 25e6 / 9)]
    z = [0.0, 7000.0 - 8000.0, 9600.0 - 9000.0]
    level = lv * sum(a * b for a, b in zip(w, z, strict=True)) / (1 + lv * sum(w))
    k = [tau2 * x for x in w]
    want = [m + (1 - ka) * level + ka * za for m, ka, za in zip([7000.0, 8000.0, 9000.0], k, z, strict=True)]
    se = [math.sqrt((1 - ka) ** 2 * 1e4 + (1 - ka) * tau2) for ka in k]
    est = posterior(policy.oracle, state, policy.oracle.estimate(state, True), PriorBatch.of(cfg, [_prior("effects", lv)]),
                    True)
    assert est.value[0] == pytest.approx(want, rel=1e-12)
    assert est.stderr is not None and est.stderr[0] == pytest.approx(se, rel=1e-12)
    assert est.noise is not None and est.noise[0] == pytest.approx([3000.0, 4000.0, 5000.0])
    assert est.dof is not None and est.dof[0].tolist() == [39, 49, 59]


def test_a_player_whose_best_arm_disappoints_moves_away_from_it_only_with_arm_effects() -> None:
    """A player who pulled only C and saw 8,000 a day (the population's C: 9,000, B: 8,500). The
    "levels" model reads it all as a low level and keeps B 500 below C; the arm-effect models
    read part of it as C's own effect, and B becomes the better arm."""
    state = Policy(_config("arms")).fold(np.array([[2] * 30]), np.array([[8000.0] * 30]), np.ones((1, 30), dtype=bool))
    base = {"oracle": "mean", "mean": [7000.0, 8500.0, 9000.0], "tau2": [1e6] * 3, "mean_var": [1e4] * 3,
            "sigma2": [25e6] * 3, "players": [100] * 3}
    levels_cfg = BanditConfig(arm_values=ARMS, strategy={"kind": "kg"}, pooling={"kind": "empirical_bayes"})
    values = {}
    for name, cfg, params in [("levels", levels_cfg, base),
                              ("arms", _config("arms"), {**base, "model": "arms", "level_var": 0.0}),
                              ("effects", _config("effects"), {**base, "model": "effects", "level_var": 1e5})]:
        policy = Policy(cfg)
        est = posterior(policy.oracle, state, policy.oracle.estimate(state, True),
                        PriorBatch.of(cfg, [Prior(params, 100, 3000)]), True)
        values[name] = est.value[0]
    assert values["levels"][2] - values["levels"][1] == pytest.approx(500.0)
    assert values["arms"][1] == 8500.0 and values["arms"][2] < 8500.0
    assert values["effects"][1] > values["effects"][2]


def test_a_prior_of_another_model_is_refused() -> None:
    with pytest.raises(ValueError, match="model"):
        PriorBatch.of(_config("effects"), [_prior("arms", 0.0)])
    with pytest.raises(pydantic.ValidationError, match="mean oracle"):
        _config("effects", oracle={"kind": "regression"})


# --- the knowledge gradient -----------------------------------------------------------------------


def _kg_by_hand(value: list[float], se: list[float], noise: list[float], left: int) -> list[float]:
    out = []
    for a, v in enumerate(value):
        step = se[a] ** 2 / math.sqrt(se[a] ** 2 + noise[a] ** 2)
        rival = max(x for b, x in enumerate(value) if b != a)
        z = -abs(v - rival) / step
        out.append(v + left * step * (z * stats.norm.cdf(z) + stats.norm.pdf(z)))
    return out


def test_knowledge_gradient_scores_by_hand() -> None:
    value, se, noise = [9000.0, 8800.0, 7000.0], [200.0, 900.0, 1500.0], [5000.0, 5000.0, 6000.0]
    est = Estimate(np.array([value]), np.array([se]), np.array([[10, 10, 10]]), np.array([[30, 3, 1]]),
                   noise=np.array([noise]))
    kg = KnowledgeGradient(KnowledgeGradientConfig(horizon=70))
    for day in (1, 35, 69):
        assert kg.scores(est, day)[0] == pytest.approx(_kg_by_hand(value, se, noise, 70 - day), rel=1e-12)
    # from the last day on, the scores are the estimates: the best estimate is chosen
    assert kg.scores(est, 70)[0].tolist() == value and kg.scores(est, 90)[0].tolist() == value
    # the bonus grows with the days left: arm 1 overtakes arm 0 early in the study, not late
    early, late = kg.scores(est, 1)[0], kg.scores(est, 69)[0]
    assert early[1] > early[0] and late[1] < late[0]
    longer = KnowledgeGradient(KnowledgeGradientConfig(horizon=400)).scores(est, 1)[0]
    assert longer[1] - value[1] > early[1] - value[1] > late[1] - value[1] > 0.0


@pytest.mark.parametrize("pulls", [1, 4])
def test_knowledge_gradient_on_per_row_days_scores_each_row_as_its_day_alone(pulls: int) -> None:
    """Rolling enrollment's batches: rows on their own study days (past the horizon too) score
    and explore bit for bit as a batch of their day alone."""
    rng = np.random.default_rng(3)
    n = 12
    est = Estimate(rng.normal(9000.0, 300.0, (n, 3)), rng.uniform(100.0, 1500.0, (n, 3)), np.full((n, 3), 10),
                   rng.integers(1, 30, (n, 3)), noise=rng.uniform(3000.0, 6000.0, (n, 3)))
    days = np.array([1, 2, 2, 5, 33, 60, 66, 67, 68, 69, 70, 75], dtype=np.int64)
    kg = KnowledgeGradient(KnowledgeGradientConfig(horizon=70, pulls=pulls, pilot_day=2))
    scores, explore = kg.scores(est, days), kg.explore_probability(days)
    for j, day in enumerate(days.tolist()):
        one = Estimate(est.value[j:j + 1], est.stderr[j:j + 1], est.dof[j:j + 1], est.count[j:j + 1],
                       noise=est.noise[j:j + 1])
        assert scores[j].tobytes() == kg.scores(one, day)[0].tobytes()
        assert explore[j] == kg.explore_probability(day)


def test_knowledge_gradient_without_noise_uses_the_sample_deviation_and_tries_unknown_arms() -> None:
    """Unpooled (the mean oracle): noise = stderr sqrt(n); an arm without a finite stderr first."""
    cfg = BanditConfig(arm_values=ARMS, strategy={"kind": "kg", "horizon": 20})
    policy = Policy(cfg)
    state = policy.fold(np.array([[0, 0, 0, 1, 1, 2], [0, 0, 1, 1, 2, 2]]),
                        np.array([[10.0, 12.0, 14.0, 20.0, 26.0, 5.0], [1.0, 3.0, 5.0, 9.0, 2.0, 4.0]]),
                        np.ones((2, 6), dtype=bool))
    est = policy.oracle.estimate(state, True)
    scores = policy.strategy.scores(est, 3)  # type: ignore[union-attr]
    assert math.isinf(scores[0][2])  # one pull of C: no sample deviation yet
    assert est.stderr is not None
    noise = (est.stderr[1] * np.sqrt(est.count[1])).tolist()
    assert scores[1] == pytest.approx(_kg_by_hand(est.value[1].tolist(), est.stderr[1].tolist(), noise, 17), rel=1e-12)
    d = policy.decide(state, 3, *policy.draws(player_keys(1, ["a", "b"]), 3))
    assert d.arms[0] == 2 and d.probabilities is not None and d.probabilities[0].tolist() == [0.0, 0.0, 1.0]
    assert set(REASON for REASON in d.reason.tolist()) == {2}  # exploit
