"""A cohort of virtual players through the live API with pooling on (a uvicorn process on
loopback; the replays on SQLite, the snapshot record on PostgreSQL): at every virtual day's end, after the day's rewards, the replay
asks for a prior snapshot (POST /experiments/{id}/priors), and every decision must equal the
engine's cohort mode (the cohort's prior refreshed after every day) in arm, propensity, every
arm's probability and reason; every decision after day 1 records the snapshot made the evening
before."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from app.bandit import PoolingConfig
from sim.engine import Cell
from sim.experiments import cell, simulator
from sim.harness.server import ServerProcess
from sim.pooled import personalized_cell
from sim.replay.client import StrideClient
from sim.replay.runner import replay_cell
from tests.replay.conftest import on_postgres, on_sqlite, replay_matching_the_engine

PLAYERS = 3
SEED = 20261217
POOLING = PoolingConfig(kind="empirical_bayes")


def cells() -> list[Cell]:
    """Pooled cells over both oracles: Thompson on the mean oracle's posterior with heterogeneous
    players, UCBT on the regression oracle's with forced exploration."""
    return [
        cell("thompson", simulator("stationary", heterogeneity=0.1), False, pooling=POOLING),
        cell("ucbt_reg", simulator("stationary"), True, pooling=POOLING),
    ]


@pytest.fixture
def replay_server_env() -> dict[str, str]:
    return {"STRIDE_PRIOR_REFRESH_POLL_S": "0"}  # the replay asks for every snapshot itself


@pytest.mark.slow
@on_sqlite
def test_pooled_cohort_replay_has_zero_mismatches_against_the_engine(replay_server: ServerProcess) -> None:
    replayed = cells()

    doc = replay_matching_the_engine(replay_server, replayed, PLAYERS, SEED)
    assert all(row["config"]["pooling"] == {"kind": "empirical_bayes", "min_players": 2, "model": "levels",
                                            "coefficients": "every"}
               for row in doc["cells"])


@pytest.mark.slow
@on_sqlite
def test_personalizing_cells_enrolled_over_days_have_zero_mismatches(replay_server: ServerProcess) -> None:
    """The knowledge gradient over the "arms" posterior and the greedy choice over the "effects"
    posterior, heterogeneous players who enroll over 4 days, one a day (the snapshot asked for at
    the end of every calendar day): every decision equals the engine's rolling enrollment."""
    sim = simulator("stationary", heterogeneity=0.2)
    replayed = [personalized_cell("kg:arms", sim), personalized_cell("greedy:effects", sim)]
    doc = replay_matching_the_engine(replay_server, replayed, 4, SEED, enroll_days=4)
    assert doc["enroll_days"] == 4
    assert [row["config"]["pooling"]["model"] for row in doc["cells"]] == ["arms", "effects"]
    assert [row["config"]["strategy"]["kind"] for row in doc["cells"]] == ["kg", "egreedy"]


@pytest.mark.slow
@on_postgres
def test_pooled_decisions_record_the_evening_snapshot(replay_server: ServerProcess) -> None:
    pooled = cell("thompson", simulator("stationary"), False, pooling=POOLING)

    async def go() -> Any:
        async with StrideClient(replay_server.url, key=replay_server.admin_key, concurrency=8) as client:
            return await replay_cell(client, pooled, n_players=4, seed=SEED)

    result = asyncio.run(go())
    ids = sorted(result.priors)
    assert len(ids) == 69  # one snapshot at the end of every day but the last
    for log in result.logs:
        assert log[0].prior_snapshot_id is None  # day 1: no snapshot yet
        assert [d.prior_snapshot_id for d in log[1:]] == ids  # day t: the snapshot of day t - 1's end
    pooled_snaps = [s for s in result.priors.values() if s["pooled"]]
    assert pooled_snaps and all(s["players"] == 4 for s in pooled_snaps)
    assert [result.priors[i]["observations"] for i in ids] == [4 * d for d in range(1, 70)]
