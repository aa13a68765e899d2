import numpy as np
import pytest

from app.bandit import REASONS, RegressionOracleConfig
from sim.engine import Cell, CellResult, run, trajectories
from sim.experiments import cell, paper_cells, simulator
from sim.simulators import ARM_HIGH, ARM_LOW, BLOCK

CELLS = [
    cell("ucb1", simulator("stationary"), False),
    cell("ucbt", simulator("pattern"), True),
    cell("egreedy_reg", simulator("pattern"), False),
    cell("edecr", simulator("stationary"), True),
]


def _same(a: list[CellResult], b: list[CellResult]) -> None:
    for x, y in zip(a, b, strict=True):
        assert (x.overall, x.overall_se, x.last7, x.last7_se, x.runs) == (y.overall, y.overall_se, y.last7, y.last7_se, y.runs)
        np.testing.assert_array_equal(x.daily, y.daily)
        assert x.arms is not None and y.arms is not None
        np.testing.assert_array_equal(x.arms, y.arms)


@pytest.fixture(scope="module")
def reference() -> list[CellResult]:
    return run(CELLS, 3, 3 * BLOCK + 100, chunk=BLOCK, keep_arms=True)


@pytest.mark.slow
def test_workers_do_not_change_results(reference: list[CellResult]) -> None:
    _same(reference, run(CELLS, 3, 3 * BLOCK + 100, chunk=BLOCK, workers=2, keep_arms=True))


@pytest.mark.parametrize("chunk", [2 * BLOCK, 4 * BLOCK])
def test_chunk_size_does_not_change_results(reference: list[CellResult], chunk: int) -> None:
    _same(reference, run(CELLS, 3, 3 * BLOCK + 100, chunk=chunk, keep_arms=True))


def test_a_run_alone_is_the_run_in_a_chunk(reference: list[CellResult]) -> None:
    ids = [3 * BLOCK + 99, 7, BLOCK]
    for c, res in zip(CELLS, reference, strict=True):
        tr = trajectories(c, 3, ids)
        assert res.arms is not None
        np.testing.assert_array_equal(tr.arms, res.arms[ids])
        alone = trajectories(c, 3, ids[:1])
        np.testing.assert_array_equal(alone.arms[0], tr.arms[0])
        np.testing.assert_array_equal(alone.rewards[0], tr.rewards[0])


def test_aggregates_match_the_trajectories(reference: list[CellResult]) -> None:
    runs = 3 * BLOCK + 100
    for c, res in zip(CELLS, reference, strict=True):
        tr = trajectories(c, 3, np.arange(runs))
        per_run = tr.rewards.mean(axis=1)
        last7 = tr.rewards[:, -7:].mean(axis=1)
        np.testing.assert_allclose(res.overall, per_run.mean(), rtol=1e-12)
        np.testing.assert_allclose(res.overall_se, per_run.std(ddof=1) / np.sqrt(runs), rtol=1e-9)
        np.testing.assert_allclose(res.last7, last7.mean(), rtol=1e-12)
        np.testing.assert_allclose(res.last7_se, last7.std(ddof=1) / np.sqrt(runs), rtol=1e-9)
        np.testing.assert_allclose(res.daily, tr.rewards.mean(axis=0), rtol=1e-12)


def test_rewards_follow_the_simulator_and_streams_are_common() -> None:
    ids = np.arange(500)
    sim = simulator("pattern")
    steps, adjust = sim.streams(5, ids)
    a, b = trajectories(CELLS[1], 5, ids), trajectories(CELLS[2], 5, ids)
    for tr in (a, b):
        low = ARM_LOW[tr.arms]
        expected = np.rint(steps.T * (1 + low + (ARM_HIGH[tr.arms] - low) * adjust.T))
        np.testing.assert_array_equal(tr.rewards, expected)
        assert (tr.rewards == np.rint(tr.rewards)).all()
    same = a.arms == b.arms
    assert same.sum() > 1000
    np.testing.assert_array_equal(a.rewards[same], b.rewards[same])


def test_forced_exploration_and_ucbt_minimum() -> None:
    forced = trajectories(cell("egreedy", simulator("stationary"), True), 1, np.arange(300))
    first = forced.arms[:, :12]
    for arm in range(3):
        assert ((first == arm).sum(axis=1) == 4).all()
    assert forced.forced[:, :12].all() and not forced.forced[:, 12:].any()
    ucbt = trajectories(cell("ucbt", simulator("stationary"), False), 1, np.arange(300))
    assert ucbt.forced[:, :6].all() and not ucbt.forced[:, 6:].any()


def test_continuous_rewards_option() -> None:
    c = cell("ucb1", simulator("stationary", integer=False), False)
    tr = trajectories(c, 1, np.arange(50))
    assert (tr.rewards != np.rint(tr.rewards)).mean() > 0.99


def test_regression_options_reach_the_core() -> None:
    opts = RegressionOracleConfig(intercept=False, padding="skip", underdetermined="min_norm", ridge=0.5)
    cells = paper_cells(regression=opts)
    regs = [c for c in cells if c.name.endswith("_reg")]
    assert len(cells) == 24 and len(regs) == 8
    assert all(c.config.oracle == opts for c in regs)
    assert all(c.config.oracle.kind == "mean" for c in cells if not c.name.endswith("_reg"))


def test_bad_chunks_are_refused() -> None:
    with pytest.raises(ValueError, match="multiple of BLOCK"):
        run(CELLS[:1], 1, 10, chunk=BLOCK + 1)


def test_trajectories_keep_the_distribution_and_reason() -> None:
    base = cell("ucbt", simulator("stationary"), False)
    floored = Cell("ucbt_f", base.simulator, base.config.model_copy(update={"min_propensity": 0.05}))
    for c in (base, floored):
        tr = trajectories(c, 2, np.arange(200))
        assert tr.probabilities.shape == (200, 70, 3) and tr.reason.shape == (200, 70)
        np.testing.assert_allclose(tr.probabilities.sum(axis=2), 1.0, atol=1e-12)
        chosen = np.take_along_axis(tr.probabilities, tr.arms[:, :, None], axis=2)[:, :, 0]
        assert chosen.tobytes() == tr.propensity.tobytes()
        assert (tr.probabilities >= c.config.min_propensity).all()
        names = {REASONS[r] for r in np.unique(tr.reason)}
        assert {"forced", "exploit"} <= names and ("floor" in names) == (c is floored)
