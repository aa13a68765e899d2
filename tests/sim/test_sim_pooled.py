"""Learning across players in the simulation: heterogeneous simulators, cohort mode, ``sim pooled``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.bandit import Policy, PoolingConfig, fit_prior, player_keys
from sim.__main__ import main
from sim.beyond import bound
from sim.engine import CellResult, run, trajectories
from sim.experiments import cell, simulator
from sim.pooled import cohort_bound, cohort_fixed_arm, personalized_cell
from sim.simulators import ARM_HIGH, ARM_LOW, BLOCK, Simulator

POOL = PoolingConfig(kind="empirical_bayes")


@pytest.mark.parametrize("name", ["stationary", "pattern"])
def test_heterogeneity_zero_is_the_paper_simulator_bit_for_bit(name: str) -> None:
    paper, zero, spread = Simulator(name), Simulator(name, heterogeneity=0.0), Simulator(name, heterogeneity=0.15)
    assert zero == paper and zero.shifts(3, np.arange(10)) is None
    ids = np.arange(BLOCK - 50, BLOCK + 50)
    s0, u0 = paper.streams(3, ids)
    s1, u1 = spread.streams(3, ids)  # h changes no base step or adjustment uniform
    assert s0.tobytes() == s1.tobytes() and u0.tobytes() == u1.tobytes()
    arms = np.arange(ids.size) % 3
    plain = paper.rewards(s0[0], u0[0], arms)
    assert plain.tobytes() == spread.rewards(s0[0], u0[0], arms, np.zeros((ids.size, 3))).tobytes()
    # The engine: an h = 0 cell plays exactly the paper's cell.
    a = run([cell("ucbt", paper, False)], 4, 300, chunk=BLOCK, keep_arms=True)[0]
    b = run([cell("ucbt", zero, False)], 4, 300, chunk=BLOCK, keep_arms=True)[0]
    assert a.arms is not None and b.arms is not None and a.arms.tobytes() == b.arms.tobytes()
    assert (a.overall, a.overall_se) == (b.overall, b.overall_se)


def test_shifts_are_per_player_and_arm_within_h() -> None:
    sim = Simulator("stationary", integer=False, heterogeneity=0.2)
    ids = np.array([5, BLOCK + 7, 5, 3 * BLOCK])
    d = sim.shifts(9, ids)
    assert d is not None and d.shape == (4, 3) and np.abs(d).max() <= 0.2
    assert d[0].tobytes() == d[2].tobytes() and d[0].tobytes() != d[1].tobytes()
    alone = sim.shifts(9, [BLOCK + 7])
    assert alone is not None and alone[0].tobytes() == d[1].tobytes()  # not a function of the batch
    many = sim.shifts(9, np.arange(20_000))
    assert many is not None and abs(many.mean()) < 0.01 and abs(many.std() - 0.2 / np.sqrt(3)) < 0.005
    steps, u = sim.streams(9, ids)
    for arm in range(3):
        r = sim.rewards(steps[0], u[0], np.full(4, arm), d) / steps[0] - 1.0
        assert ((r >= ARM_LOW[arm] + d[:, arm] - 1e-12) & (r <= ARM_HIGH[arm] + d[:, arm] + 1e-12)).all()
    # The same uniforms scaled by h: the values of h share their random numbers.
    half = Simulator("stationary", heterogeneity=0.1).shifts(9, ids)
    assert half is not None
    np.testing.assert_allclose(half * 2, d, rtol=1e-12)


def test_best_arm_is_per_player() -> None:
    sim = Simulator("stationary", heterogeneity=0.2)
    d = sim.shifts(1, np.arange(5000))
    best = sim.best_arms(d, 5000)
    assert d is not None
    np.testing.assert_array_equal(best, np.argmax((ARM_LOW + ARM_HIGH) / 2 + d, axis=1))
    assert 0.15 < (best != 2).mean() < 0.6  # players' best arms often differ
    assert (Simulator("stationary").best_arms(None, 3) == 2).all()


def test_cohort_bound_plays_each_players_best_arm() -> None:
    sim = simulator("stationary")
    ours = cohort_bound(sim, 5, 600, 200, BLOCK)
    assert ours.overall == pytest.approx(bound(sim, 5, 600).overall, rel=1e-12)
    spread = simulator("stationary", heterogeneity=0.2)
    hetero = cohort_bound(spread, 5, 600, 200, BLOCK)
    steps, u = spread.streams(5, np.arange(600))
    d = spread.shifts(5, np.arange(600))
    best = spread.best_arms(d, 600)
    per_arm = [np.mean([spread.rewards(steps[t], u[t], np.full(600, a), d) for t in range(70)], axis=0)
               for a in range(3)]
    assert hetero.overall == pytest.approx(np.choose(best, per_arm).mean(), rel=1e-12)
    assert hetero.overall >= np.max([p.mean() for p in per_arm])  # beats any one arm for all


CELLS = [cell("ucbt", simulator("stationary", heterogeneity=0.1), False, pooling=POOL),
         cell("egreedy_reg", simulator("pattern"), False, pooling=POOL),
         cell("ucbt", simulator("stationary", heterogeneity=0.1), False)]


def _same(a: list[CellResult], b: list[CellResult]) -> None:
    for x, y in zip(a, b, strict=True):
        assert (x.overall, x.overall_se, x.last7, x.last7_se, x.runs, x.cohorts) == (
            y.overall, y.overall_se, y.last7, y.last7_se, y.runs, y.cohorts)
        assert x.daily.tobytes() == y.daily.tobytes()
        assert x.arms is not None and y.arms is not None and x.arms.tobytes() == y.arms.tobytes()


@pytest.fixture(scope="module")
def cohorts() -> list[CellResult]:
    return run(CELLS, 2, 360, cohort=60, chunk=120, keep_arms=True)


def test_cohort_results_do_not_depend_on_chunks_or_workers(cohorts: list[CellResult]) -> None:
    _same(cohorts, run(CELLS, 2, 360, cohort=60, chunk=360, keep_arms=True))
    _same(cohorts, run(CELLS, 2, 360, cohort=60, chunk=60, workers=2, keep_arms=True))
    assert all(r.cohorts == 6 for r in cohorts)


def test_a_cohort_alone_is_the_cohort_in_a_run(cohorts: list[CellResult]) -> None:
    for c, res in zip(CELLS, cohorts, strict=True):
        tr = trajectories(c, 2, np.arange(120, 180), cohort=60)
        assert res.arms is not None and tr.arms.tobytes() == res.arms[120:180].astype(np.int64).tobytes()


def test_unpooled_cells_decide_alike_in_cohort_mode(cohorts: list[CellResult]) -> None:
    plain = run(CELLS[2:], 2, 360, chunk=BLOCK, keep_arms=True)[0]
    assert plain.arms is not None and cohorts[2].arms is not None
    assert plain.arms.tobytes() == cohorts[2].arms.tobytes() and plain.overall == pytest.approx(cohorts[2].overall)
    # the SEs are over the 6 cohorts' means, not over runs
    per_run = trajectories(CELLS[2], 2, np.arange(360)).rewards.mean(axis=1)
    means = per_run.reshape(6, 60).mean(axis=1)
    assert cohorts[2].overall_se == pytest.approx(means.std(ddof=1) / np.sqrt(6), rel=1e-9)
    assert plain.overall_se == pytest.approx(per_run.std(ddof=1) / np.sqrt(360), rel=1e-9)


# personalization through the regression oracle: indicator arm effects, "identified" coefficients
REG_CELLS = [personalized_cell("greedy:reg-indicator-l1", simulator("pattern", heterogeneity=0.2)),
             personalized_cell("kg:reg-indicator", simulator("pattern", heterogeneity=0.2)),
             personalized_cell("kgm16p3:reg-resid-l1", simulator("pattern", heterogeneity=0.2))]


@pytest.mark.parametrize("index", [0, 1, pytest.param(3, marks=pytest.mark.slow), pytest.param(4, marks=pytest.mark.slow), 5])
@pytest.mark.parametrize("refresh", [1, 3])
def test_cohort_mode_decides_with_fit_prior_of_the_cohort_states(index: int, refresh: int) -> None:
    """Day t's decisions are the policy's with fit_prior of the cohort's states after the last
    refresh day, as the service would compute them from its log."""
    c = [*CELLS, *REG_CELLS][index]
    ids = np.arange(40, 80)
    tr = trajectories(c, 7, ids, cohort=40, refresh_days=refresh)
    policy = Policy(c.config)
    keys = player_keys(7, [str(i) for i in ids])
    observed = np.ones(tr.arms.shape, dtype=bool)
    pooled_days = 0
    for t in range(1, 71):
        cut = (t - 1) // refresh * refresh
        prior = fit_prior(c.config, policy.fold(tr.arms[:, :cut], tr.rewards[:, :cut], observed[:, :cut]))
        pooled_days += prior is not None
        state = policy.fold(tr.arms[:, : t - 1], tr.rewards[:, : t - 1], observed[:, : t - 1])
        d = policy.decide(state, t, *policy.draws(keys, t), prior=prior)
        assert d.probabilities.tobytes() == tr.probabilities[:, t - 1].tobytes(), t
        assert d.arms.tolist() == tr.arms[:, t - 1].tolist(), t
    assert pooled_days > 50


def test_pooled_cells_need_cohort_mode() -> None:
    with pytest.raises(ValueError, match="cohort"):
        run(CELLS[:1], 0, 100)
    with pytest.raises(ValueError, match="multiple"):
        run(CELLS[:1], 0, 100, cohort=30)


@pytest.mark.slow
def test_sim_pooled_cli_writes_the_cells_and_the_baselines(tmp_path: Path) -> None:
    assert main(["pooled", "--runs", "120", "--cohort", "40", "--heterogeneity", "0,0.2", "--seed", "3",
                 "--strategies", "ucbt,egreedy_reg", "--personalized", "kg:arms", "--enroll-days", "1,10",
                 "--workers", "1", "--no-progress", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "results.json").read_text())
    assert (doc["runs"], doc["cohort"], doc["cohorts"], doc["seed"]) == (120, 40, 3, 3)
    keys = {(c["simulator"], c["heterogeneity"], c["enroll_days"], c["strategy"], c["pooled"]) for c in doc["cells"]}
    assert keys == {(s, h, e, x, p) for s in ("stationary", "pattern") for h in (0.0, 0.2) for e in (1, 10)
                    for x, p in [("ucbt", False), ("ucbt", True), ("egreedy_reg", False), ("egreedy_reg", True),
                                 ("kg:arms", True)]}
    for c in doc["cells"]:
        assert set(c) == {"simulator", "heterogeneity", "enroll_days", "strategy", "pooled", "model", "overall",
                          "overall_se", "last7", "last7_se", "headroom_share"}
        assert 6000 < c["overall"] < 11000 and c["overall_se"] > 0
        assert c["model"] == ("arms" if c["strategy"] == "kg:arms" else "levels" if c["pooled"] else None)
        h_key = repr(c["heterogeneity"])
        bound, fixed = doc["bound"][c["simulator"]][h_key], doc["fixed_arm"][c["simulator"]][h_key]
        if c["heterogeneity"] == 0.0:  # everyone's best arm is the population's: no headroom
            assert bound == fixed and c["headroom_share"] is None
        else:
            assert bound > fixed
            assert c["headroom_share"] == pytest.approx((c["overall"] - fixed) / (bound - fixed))
    assert set(doc["bound"]) == set(doc["fixed_arm"]) == {"stationary", "pattern"}
    for sim, by_h in doc["bound"].items():
        assert set(by_h) == {"0.0", "0.2"}
        for h, b in by_h.items():
            here = [c["overall"] for c in doc["cells"] if c["simulator"] == sim and c["heterogeneity"] == float(h)]
            assert b > max(here) - 3 * doc["bound_detail"][sim][h]["overall_se"]
    report = (tmp_path / "report.md").read_text()
    assert "## stationary simulator, h = 0.2, enrollment over 10 days" in report
    assert "headroom share" in report and "fixed arm" in report


def test_the_fixed_arm_baseline_plays_the_population_best_arm() -> None:
    sim = simulator("stationary", heterogeneity=0.2)
    fixed = cohort_fixed_arm(sim, 2, 200, 50, 200)
    steps, adjust = sim.range_streams(2, 0, 200)
    shifts = sim.shifts(2, np.arange(200))
    daily = np.stack([sim.rewards(steps[t], adjust[t], np.full(200, 2), shifts) for t in range(70)])
    means = daily.mean(axis=0).reshape(4, 50).mean(axis=1)
    assert fixed.overall == pytest.approx(means.mean(), rel=1e-12)
    assert fixed.overall_se == pytest.approx(means.std(ddof=1) / 2, rel=1e-9)


def test_personalizing_cell_names_over_the_regression_oracle() -> None:
    sim = simulator("pattern", heterogeneity=0.2)
    c = personalized_cell("kg35:reg-indicator-l1-r0.01:100", sim).config
    assert c.strategy.kind == "kg" and c.strategy.horizon == 35  # type: ignore[union-attr]
    assert c.oracle.kind == "regression" and (c.oracle.lags, c.oracle.ridge, c.oracle.arm_effects,  # type: ignore[union-attr]
                                              c.oracle.reference_arm) == (1, 0.01, "indicator", 2)  # type: ignore[union-attr]
    assert c.pooling is not None and (c.pooling.coefficients, c.pooling.min_players, c.forced_pulls) == (
        "identified", 100, 0)
    every = personalized_cell("ucbt:reg-indicator-refA-every", sim).config
    assert every.oracle.reference_arm == 0 and every.pooling.coefficients == "every"  # type: ignore[union-attr]
    assert personalized_cell("greedy:reg-value", sim).config.oracle.arm_effects == "value"  # type: ignore[union-attr]
    assert personalized_cell("thompson:reg-indicator", sim).config.strategy.kind == "thompson"  # the cubature's
    resid = personalized_cell("kgm16p8:reg-resid-l7:100", sim).config
    assert (resid.strategy.pulls, resid.strategy.pilot_day) == (16, 8)  # type: ignore[union-attr]
    assert (resid.oracle.padding, resid.oracle.arm_effects, resid.oracle.reference_arm) == (  # type: ignore[union-attr]
        "skip", "indicator", 2)
    assert resid.pooling is not None and resid.pooling.coefficients == "residuals"
    for bad in ("greedy35:reg-indicator", "kg:reg-value-refC", "kg:reg-both", "kgm:reg-resid", "greedyp3:arms",
                "kg:reg-resid-every"):
        with pytest.raises(ValueError):
            personalized_cell(bad, sim)
