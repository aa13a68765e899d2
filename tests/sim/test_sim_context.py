"""The contextual simulators (sim/context.py) and the engine with the day's context."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from app.bandit import Policy, PoolingConfig, RegressionOracleConfig, player_keys
from app.bandit.context import encode
from app.bandit.contextual import ContextualRegressionOracle
from app.bandit.pooling import fit_prior
from app.bandit.regression import RegressionOracle
from sim.__main__ import main
from sim.beyond import bound
from sim.context import CONTEXT_FEATURES, ContextModel, encode_days, features
from sim.context_cells import contextual_oracle, pooled_context_cell
from sim.engine import run, trajectories
from sim.experiments import cell, simulator
from sim.field import Field
from sim.pooled import cohort_bound, cohort_fixed_arm
from sim.simulators import ARM_HIGH, ARM_LOW

MODEL = ContextModel()
SEED = 11


@pytest.mark.parametrize("name", ["stationary", "pattern"])
def test_the_context_moves_only_the_base_steps_and_leaves_the_paper_streams(name: str) -> None:
    plain = simulator(name, heterogeneity=0.1)  # type: ignore[arg-type]
    ctx_sim = dataclasses.replace(plain, context=MODEL)
    ids = np.arange(4000, 4300)
    s0, u0 = plain.streams(SEED, ids)
    s1, u1 = ctx_sim.streams(SEED, ids)
    ctx = ctx_sim.contexts(SEED, ids)
    assert ctx is not None and plain.contexts(SEED, ids) is None
    np.testing.assert_array_equal(u1, u0)  # adjustments: the paper's draws
    np.testing.assert_array_equal(s1, s0 * MODEL.step_factor(ctx))  # the AR process runs on the paper's S
    np.testing.assert_array_equal(ctx_sim.shifts(SEED, ids), plain.shifts(SEED, ids))
    factor = 1 - 0.10 * ctx.weekend + 0.05 * ctx.weather - 0.15 * ctx.rain
    np.testing.assert_allclose(MODEL.step_factor(ctx), factor, rtol=0, atol=1e-15)


def test_contexts_are_a_function_of_the_run_alone() -> None:
    sim = simulator("stationary", context=MODEL)
    ids = np.array([5, 9000, 3, 4096, 4095])
    some = sim.contexts(SEED, ids)
    every = sim.contexts(SEED, np.arange(9001))
    assert some is not None and every is not None
    for k in ("weekend", "weather", "rain"):
        np.testing.assert_array_equal(getattr(some, k), getattr(every, k)[:, ids])
    np.testing.assert_array_equal(some.kappa, every.kappa[ids])
    # contiguous and gathered streams agree too (the step factor included)
    np.testing.assert_array_equal(sim.streams(SEED, ids)[0], sim.streams(SEED, np.arange(9001))[0][:, ids])


def test_the_context_values_follow_the_documented_model() -> None:
    ctx = simulator("stationary", context=MODEL).contexts(SEED, np.arange(20000))
    assert ctx is not None
    weekly = ctx.weekend[:70].reshape(10, 7, -1).sum(axis=1)
    assert (weekly == 2).all()  # two weekend days in every 7 consecutive days
    assert abs(ctx.rain.mean() - 0.3) < 0.005
    assert ctx.weather.min() >= -3 and ctx.weather.max() <= 3
    assert abs(ctx.weather.std() - 1) < 0.02 and abs(ctx.weather.mean()) < 0.02
    lag1 = np.corrcoef(ctx.weather[:-1].ravel(), ctx.weather[1:].ravel())[0, 1]
    assert abs(lag1 - 0.7) < 0.01
    assert ctx.kappa.min() >= 0 and ctx.kappa.max() <= 2 and abs(ctx.kappa.mean() - 1) < 0.02


def test_encoded_columns_equal_the_services_encoding() -> None:
    sim = simulator("pattern", context=MODEL)
    ctx = sim.contexts(SEED, np.arange(30))
    assert ctx is not None
    declared = [*CONTEXT_FEATURES[:2], CONTEXT_FEATURES[2].model_copy(update={"missing": "indicator"})]
    cols = encode_days(declared, ctx)
    assert cols.shape == (70, 30, 4)
    for t in range(70):
        for i in range(30):
            values = features(ctx, t + 1, i)
            assert isinstance(values["weekend"], bool) and isinstance(values["weather"], float)
            assert encode(declared, values) == cols[t, i].tolist()


def test_the_best_arm_differs_by_context_for_some_players() -> None:
    sim = simulator("stationary", heterogeneity=0.05, context=MODEL)
    ids = np.arange(3000)
    ctx = sim.contexts(SEED, ids)
    shifts = sim.shifts(SEED, ids)
    mod = sim.moderation(ctx)
    assert ctx is not None and shifts is not None and mod is not None
    best = sim.best_arms_by_day(shifts, mod, ids.size)
    # brute force: the expected adjustment of each arm given the day's context and the player
    centre = (ARM_LOW + ARM_HIGH) / 2
    for t in (0, 5, 33):
        for i in range(0, 3000, 97):
            m = ctx.kappa[i] * (ctx.weekend[t, i] * np.array([0, 0.15, 0]) + ctx.weather[t, i] * np.array([0.06, 0, -0.06]))
            assert best[t, i] == int(np.argmax(centre + shifts[i] + m))
    varies = (best != best[:1]).any(axis=0)
    assert 0.2 < varies.mean() < 0.95  # for some players, not all
    assert (best[ctx.weekend] == 1).mean() > 0.4  # B on weekends for many


def test_the_per_context_bound_beats_the_fixed_arm_and_every_cell() -> None:
    sim = simulator("stationary", context=MODEL)
    b, f = bound(sim, SEED, 512), bound(sim, SEED, 512, fixed=True)
    assert b.overall > f.overall + 3 * b.overall_se
    tr = trajectories(cell("ucbt_reg", sim, False, regression=contextual_oracle("indicator", ("weekend",))),
                      SEED, np.arange(512))
    assert tr.rewards.mean() < b.overall
    # the paper's simulator: the bound is the fixed arm, bit for bit as before
    plain = simulator("stationary")
    assert vars(bound(plain, SEED, 300)) == vars(bound(plain, SEED, 300, fixed=True))


@pytest.mark.parametrize("name", ["stationary", "pattern"])
def test_a_contextual_config_without_features_is_the_regression_oracle_bit_for_bit(name: str) -> None:
    sim = simulator(name)  # type: ignore[arg-type]
    plain = cell("ucbt_reg", sim, True)
    empty = cell("ucbt_reg", sim, True, regression=RegressionOracleConfig.model_validate(
        {"context": [], "arm_effects": "value", "interactions": []}))
    a, b = trajectories(plain, SEED, np.arange(200)), trajectories(empty, SEED, np.arange(200))
    for k in ("arms", "rewards", "propensity", "probabilities", "reason"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    # and the contextual oracle's code itself, given no features, estimates what the paper's does
    config = RegressionOracleConfig.model_validate({})
    ctx_oracle, paper = ContextualRegressionOracle(config, (-0.2, -0.1, 0.0)), RegressionOracle(config, (-0.2, -0.1, 0.0))
    observed = np.ones_like(a.arms, dtype=bool)
    s1 = ctx_oracle.fold(a.arms, a.rewards, observed)
    s2 = paper.fold(a.arms, a.rewards, observed)
    e1, e2 = ctx_oracle.estimate(s1, True), paper.estimate(s2, True)
    np.testing.assert_array_equal(e1.value, e2.value)
    np.testing.assert_array_equal(e1.stderr, e2.stderr)


def test_non_contextual_cells_in_the_paper_simulators_are_unchanged() -> None:
    """A simulator without a context model gives the same results whether or not a contextual
    cell runs beside it (shared streams), and the same as a context model would not touch."""
    sim = simulator("stationary")
    plain = [cell("egreedy_reg", sim, False), cell("ucbt", sim, False)]
    ctx_cell = cell("ucbt_reg", simulator("stationary", context=MODEL), False,
                    regression=contextual_oracle("value"))
    alone = run(plain, SEED, 1000, progress=False)
    mixed = run([*plain, ctx_cell], SEED, 1000, progress=False)
    for x, y in zip(alone, mixed[:2], strict=True):
        assert (x.overall, x.overall_se, x.last7) == (y.overall, y.overall_se, y.last7)


@pytest.mark.parametrize("strategy", ["ucbt_reg", "thompson_reg"])
def test_contextual_cells_decide_as_the_single_player_path(strategy: str) -> None:
    """Each engine decision of a contextual cell equals the core's single-player path (the
    service's) folded from the run's history with each day's encoded context dict; Thompson over
    indicator arm effects draws from the correlated posterior (app.bandit.cubature)."""
    sim = simulator("pattern", context=MODEL)
    c = cell(strategy, sim, False, regression=contextual_oracle("indicator", ("weekend", "weather")))
    ids = np.array([2, 4100])
    tr = trajectories(c, SEED, ids)
    ctx = sim.contexts(SEED, ids)
    assert ctx is not None
    policy = Policy(c.config)
    for j, run_id in enumerate(ids.tolist()):
        key = int(player_keys(SEED, [str(run_id)])[0])
        cols = [policy.encode_context(features(ctx, t + 1, j)) for t in range(70)]
        for t in range(0, 70, 7):
            state = policy.fold_one(tr.arms[j, :t].tolist(), tr.rewards[j, :t].tolist(), [True] * t, cols[:t])
            d = policy.decide_one(state, t + 1, *policy.draws_one(key, t + 1), context=cols[t])
            assert d.arm == tr.arms[j, t] and d.probabilities == tuple(tr.probabilities[j, t].tolist())


@pytest.mark.slow
def test_results_do_not_depend_on_chunks_or_workers() -> None:
    sim = simulator("stationary", context=MODEL)
    c = cell("egreedy_reg", sim, False, regression=contextual_oracle("indicator", ("weekend",)))
    a = run([c], SEED, 8192, progress=False)[0]
    b = run([c], SEED, 8192, chunk=4096, workers=2, progress=False)[0]
    assert (a.overall, a.overall_se, a.last7, a.last7_se) == (b.overall, b.overall_se, b.last7, b.last7_se)


def test_context_features_need_a_context_model_and_no_field() -> None:
    feats = contextual_oracle("value")
    with pytest.raises(ValueError, match="no context model"):
        run([cell("ucbt_reg", simulator("stationary"), False, regression=feats)], SEED, 64, progress=False)
    sim = simulator("stationary", context=MODEL)
    fielded = dataclasses.replace(cell("ucbt_reg", sim, False, regression=feats), field=Field(offline_share=0.1))
    with pytest.raises(ValueError, match="contextual cells"):
        run([fielded], SEED, 64, progress=False)


def test_pooled_contextual_cells_run_in_cohort_mode() -> None:
    sim = simulator("stationary", context=MODEL)
    c = cell("ucbt_reg", sim, False, regression=contextual_oracle("value", ("weekend",)),
             pooling=PoolingConfig(kind="empirical_bayes"))
    tr = trajectories(c, SEED, np.arange(40), cohort=20, refresh_days=7)
    assert tr.arms.shape == (40, 70) and np.isfinite(tr.rewards).all()


def test_sim_context_command(tmp_path: Path) -> None:
    assert main(["context", "--runs", "64", "--seed", "3", "--workers", "1", "--no-progress", "--out", str(tmp_path),
                 "--strategies", "ucbt_reg,thompson_reg", "--variants", "value,indicator:weekend"]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    names = {(c["simulator"], c["cell"]) for c in doc["cells"]}
    assert names == {(s, n) for s in ("stationary", "pattern") for n in (
        "ucbt_reg", "ucbt_reg:value", "ucbt_reg:indicator:weekend", "thompson_reg", "thompson_reg:value")}
    for s in ("stationary", "pattern"):
        assert doc["bound"][s]["overall"] > doc["fixed_arm"][s]["overall"]
    report = (tmp_path / "report.md").read_text()
    assert "per-context bound" in report and "vs twin" in report




def test_a_pooled_contextual_cell_is_its_twin_with_the_features() -> None:
    sim = simulator("stationary", context=MODEL)
    twin = pooled_context_cell("kg:reg-indicator-l1:100", sim)
    ctx = pooled_context_cell("kg:reg-indicator-l1:100@ctx:weekend+weather", sim)
    a, b = twin.config.model_dump(mode="json"), ctx.config.model_dump(mode="json")
    assert b["oracle"]["interactions"] == ["weekend", "weather"]
    assert [f["name"] for f in b["oracle"]["context"]] == ["weekend", "weather", "rain"] and not a["oracle"]["context"]
    for k in ("context", "interactions"):
        a["oracle"].pop(k), b["oracle"].pop(k)
    assert a == b and a["pooling"]["min_players"] == 100 and a["oracle"]["lags"] == 1
    assert not pooled_context_cell("greedy:reg-value-l1@ctx", sim).config.oracle.interactions  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="regression model"):
        pooled_context_cell("kg:arms:100@ctx", sim)
    with pytest.raises(ValueError, match="unknown pooled contextual cell"):
        pooled_context_cell("kg:reg-indicator-l1@ctxweekend", sim)


def test_a_pooled_contextual_cell_in_cohort_mode_decides_as_decide_one() -> None:
    """Each engine decision of a pooled contextual cell (cohort mode, the prior refreshed daily)
    equals the single-player path with fit_prior of the cohort's states after the previous day."""
    sim = simulator("stationary", context=MODEL)
    c = pooled_context_cell("kg:reg-indicator-l1:2@ctx:weekend+weather", sim)
    ids = np.arange(30, 60)
    tr = trajectories(c, SEED, ids, cohort=30)
    contexts = sim.contexts(SEED, ids)
    assert contexts is not None
    x = encode_days(CONTEXT_FEATURES, contexts).transpose(1, 0, 2)  # (n, h, c)
    policy = Policy(c.config)
    keys = player_keys(SEED, [str(i) for i in ids])
    observed = np.ones(tr.arms.shape, dtype=bool)
    pooled = 0
    for t in range(1, 71, 6):
        prior = fit_prior(c.config, policy.fold(tr.arms[:, : t - 1], tr.rewards[:, : t - 1], observed[:, : t - 1],
                                                x[:, : t - 1]))
        pooled += prior is not None
        for j in range(0, 30, 3):
            state = policy.fold_one(tr.arms[j, : t - 1].tolist(), tr.rewards[j, : t - 1].tolist(), [True] * (t - 1),
                                    x[j, : t - 1].tolist())
            d = policy.decide_one(state, t, *policy.draws_one(int(keys[j]), t), prior=prior, context=x[j, t - 1].tolist())
            assert d.arm == tr.arms[j, t - 1] and d.probabilities == tuple(tr.probabilities[j, t - 1].tolist()), (t, j)
    assert pooled >= 10


def test_sim_context_command_in_cohort_mode(tmp_path: Path) -> None:
    args = ["context", "--runs", "40", "--seed", "3", "--workers", "1", "--no-progress", "--out", str(tmp_path),
            "--simulators", "stationary", "--strategies", "", "--personalized", "greedy:reg-indicator-l1:2"]
    with pytest.raises(SystemExit, match="--cohort"):
        main(args)
    assert main([*args, "--cohort", "20", "--chunk", "40"]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["cohort"] == 20
    got = {c["cell"]: (c["twin"], c["pooled"], c["contextual"]) for c in doc["cells"]}
    twin = "greedy:reg-indicator-l1:2"
    assert got == {twin: (twin, True, False), f"{twin}@ctx": (twin, True, True),
                   f"{twin}@ctx:weekend+weather": (twin, True, True)}
    sim = simulator("stationary", context=ContextModel())
    assert doc["bound"]["stationary"] == vars(cohort_bound(sim, 3, 40, 20, 40))
    assert doc["fixed_arm"]["stationary"] == vars(cohort_fixed_arm(sim, 3, 40, 20, 40))
    report = (tmp_path / "report.md").read_text()
    assert "2 cohorts of 20" in report and f"| {twin}@ctx | " in report
    # named contextual cells alone, no expansion
    assert main([*args[:-1], f"{twin}@ctx:weekend,greedy:reg-value-l1:2", "--pooled-interactions", "",
                 "--cohort", "20", "--chunk", "40"]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert [c["cell"] for c in doc["cells"]] == [f"{twin}@ctx:weekend", "greedy:reg-value-l1:2"]
