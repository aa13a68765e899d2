"""The service reproduces the engine decision by decision: every strategy, both simulators, both
exploration settings, a few players over the whole 70-day horizon, in process."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.experiments import STRATEGIES, cell, paper_cells, simulator
from sim.replay.client import StrideClient
from sim.replay.equivalence import compare_with_engine
from sim.replay.run import run_replay
from sim.replay.runner import replay_cell

# CI budget: a request costs the in-process service about 3 ms of CPU here, so the 24-cell grid
# runs one player per cell (70 decisions each) and two regression cells run more players.
N_PLAYERS = 1
SEED = 20260101


@pytest.mark.slow
@pytest.mark.parametrize("forced", [False, True], ids=["no-forced", "forced"])
@pytest.mark.parametrize("sim_name", ["stationary", "pattern"])
def test_replay_equals_engine_for_every_strategy(inprocess, sim_name: str, forced: bool) -> None:
    cells = [c for c in paper_cells() if c.simulator.name == sim_name and (c.config.forced_pulls == 4) == forced]
    assert [c.name for c in cells] == list(STRATEGIES)

    async def go(client: StrideClient) -> dict:
        return await run_replay(client, cells, n_players=N_PLAYERS, seed=SEED, progress=False)

    doc = inprocess(go)
    assert doc["failures"] == []
    assert doc["equivalence"] == {
        "decisions": len(cells) * N_PLAYERS * 70, "mismatches": 0, "propensity_mismatches": 0,
        "probability_mismatches": 0, "reason_mismatches": 0, "reward_mismatches": 0,
    }
    assert doc["core_check"] == {"decisions": len(cells) * N_PLAYERS * 70, "mismatches": 0}
    assert {r["strategy"] for r in doc["cells"]} == set(STRATEGIES)
    for row in doc["cells"]:
        assert row["simulator"] == sim_name and row["forced"] is forced
        assert 3000 < row["overall"] < 20000 and 3000 < row["last7"] < 30000


@pytest.mark.slow
@pytest.mark.parametrize(
    ("strategy", "sim_name", "forced"), [("egreedy_reg", "pattern", True), ("edecr_reg", "stationary", False)]
)
def test_replay_equals_engine_with_more_players(inprocess, strategy: str, sim_name: str, forced: bool) -> None:
    cells = [cell(strategy, simulator(sim_name), forced)]

    async def go(client: StrideClient) -> dict:
        return await run_replay(client, cells, n_players=4, seed=SEED + 1, progress=False)

    doc = inprocess(go)
    assert doc["failures"] == []
    assert doc["equivalence"]["decisions"] == 4 * 70
    assert doc["equivalence"]["mismatches"] == 0 and doc["equivalence"]["propensity_mismatches"] == 0


@pytest.mark.slow
def test_engine_comparison_detects_a_different_policy(inprocess) -> None:
    """The check can fail: a replay of one config compared with the engine run of another."""
    played = cell("egreedy_reg", simulator("pattern"), False)
    other = cell("egreedy_reg", simulator("pattern"), False, param=0.9)

    async def go(client: StrideClient):
        return await replay_cell(client, played, n_players=3, seed=SEED)

    result = inprocess(go)
    assert compare_with_engine(result).ok
    eq = compare_with_engine(dataclasses.replace(result, cell=other))
    assert eq.decisions == 3 * 70 and eq.mismatches > 0 and eq.details
    # and a single flipped arm is one mismatch
    result.logs[1][40].arm = (result.logs[1][40].arm + 1) % 3
    eq = compare_with_engine(result)
    assert eq.mismatches == 1 and "player 1 day 41" in eq.details[0]


def test_engine_comparison_counts_a_distribution_or_reason_that_differs(inprocess) -> None:
    """One entry of one logged distribution off by one ulp, another decision's reason changed, a
    third without a distribution: each is a mismatch, and the check is no longer ok."""
    played = cell("ucbt", simulator("stationary"), True)

    async def go(client: StrideClient):
        return await replay_cell(client, played, n_players=2, seed=SEED)

    result = inprocess(go)
    eq = compare_with_engine(result)
    assert eq.ok and eq.probability_mismatches == 0 and eq.reason_mismatches == 0
    d = result.logs[0][30]
    p = list(d.probabilities)
    p[(d.arm + 1) % 3] = float(np.nextafter(p[(d.arm + 1) % 3], 1.0))
    d.probabilities = tuple(p)
    result.logs[1][50].reason = "explore" if result.logs[1][50].reason != "explore" else "exploit"
    result.logs[1][60].probabilities = None
    eq = compare_with_engine(result)
    assert (eq.mismatches, eq.propensity_mismatches, eq.probability_mismatches, eq.reason_mismatches) == (0, 0, 2, 1)
    assert not eq.ok and any("player 0 day 31" in x for x in eq.details)


def test_engine_comparison_refuses_faulty_replays(inprocess) -> None:
    from sim.replay.faults import Faults

    async def go(client: StrideClient):
        return await replay_cell(client, cell("ucb1", simulator("stationary"), False), n_players=2, seed=1,
                                 faults=Faults(drop=0.3))

    result = inprocess(go)
    with pytest.raises(ValueError, match="fault-free"):
        compare_with_engine(result)
    assert np.isnan(result.rewards_by_calendar_day()).any()
