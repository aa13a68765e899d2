"""Contextual cells through the live API (a uvicorn process on loopback over SQLite; the context
columns' storage on both databases is tests/service/test_context.py's): every next-arm sends the player's context of that day, the service answers
and stores it, and every decision equals the engine's (arm, propensity, every arm's probability,
reason, reward) and the core's recomputation from the stored contexts."""

from __future__ import annotations

import pytest

from sim.context import ContextModel
from sim.context_cells import contextual_oracle
from sim.experiments import cell, simulator
from sim.harness.server import ServerProcess
from tests.replay.conftest import on_sqlite, replay_matching_the_engine

SEED = 20260331


@pytest.mark.slow
@on_sqlite
def test_contextual_cells_replay_with_zero_mismatches(replay_server: ServerProcess) -> None:
    sims = [simulator("stationary", context=ContextModel()), simulator("pattern", heterogeneity=0.1,
                                                                        context=ContextModel())]
    cells = [
        cell("ucbt_reg", sims[0], False, regression=contextual_oracle("indicator", ("weekend", "weather"))),
        cell("thompson_reg", sims[1], False, regression=contextual_oracle("value", ("weekend",))),
    ]
    doc = replay_matching_the_engine(replay_server, cells, 3, SEED)
    features = [[f["name"] for f in row["config"]["oracle"]["context"]] for row in doc["cells"]]
    assert features == [["weekend", "weather", "rain"]] * 2


@pytest.mark.slow
@on_sqlite
def test_a_non_contextual_cell_in_a_contextual_simulator_sends_no_context(replay_server: ServerProcess) -> None:
    """The twin: no context sent (the answers' and the history's context is null), the rewards move
    with the context all the same, and the engine agrees."""
    doc = replay_matching_the_engine(replay_server, [cell("egreedy_reg", simulator(
        "pattern", context=ContextModel()), True)], 3, SEED)
    assert doc["cells"][0]["config"]["oracle"]["context"] == []
