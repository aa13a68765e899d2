"""Floored and posterior-sampling cells replayed through a live server (uvicorn on loopback, the
server the replay tools start themselves) on a fresh PostgreSQL database, the suite's replay of the
production database (the other replays run on SQLite): the engine agrees decision by
decision on arms, propensities, every arm's probability and the reason."""

from __future__ import annotations

import pytest

from app.bandit import BanditConfig
from sim.engine import Cell
from sim.experiments import cell, simulator
from sim.harness.server import ServerProcess
from tests.replay.conftest import on_postgres, replay_matching_the_engine

PLAYERS = 3
SEED = 20261216


def floored(base: Cell, floor: float) -> Cell:
    config = BanditConfig.model_validate({**base.config.model_dump(), "min_propensity": floor})
    return Cell(f"{base.name}_f{floor:g}", base.simulator, config)


def thompson_reg(sim_name: str, forced: bool) -> Cell:
    """Thompson sampling over the paper's regression oracle (the egreedy_reg cell's oracle and arms)."""
    base = cell("egreedy_reg", simulator(sim_name), forced)
    config = BanditConfig.model_validate({**base.config.model_dump(), "strategy": {"kind": "thompson"}})
    return Cell("thompson_reg", base.simulator, config)


def cells() -> list[Cell]:
    return [
        thompson_reg("stationary", False),
        floored(cell("ucbt", simulator("stationary"), True), 0.05),
        floored(thompson_reg("pattern", True), 0.05),
    ]


@pytest.mark.slow
@on_postgres
def test_replay_of_floored_and_thompson_cells_has_zero_mismatches(replay_server: ServerProcess) -> None:
    assert replay_server.url.startswith("http://127.0.0.1:")
    replayed = cells()

    doc = replay_matching_the_engine(replay_server, replayed, PLAYERS, SEED)
    assert [row["config"]["min_propensity"] for row in doc["cells"]] == [c.config.min_propensity for c in replayed]
    assert [row["config"]["strategy"]["kind"] for row in doc["cells"]] == ["thompson", "ucbt", "thompson"]
