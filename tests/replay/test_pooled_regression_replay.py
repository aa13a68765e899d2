"""The knowledge gradient over the regression oracle's pooled coefficients through the live API
(a uvicorn process on loopback over SQLite): every decision equals the engine's cohort
mode, the prior snapshot asked for at every virtual day's end. A module of its own, so that the
suite's workers run it beside the other pooled replays."""

from __future__ import annotations

import pytest

from sim.experiments import simulator
from sim.harness.server import ServerProcess
from sim.pooled import personalized_cell
from tests.replay.conftest import on_sqlite, replay_matching_the_engine

SEED = 20261217


@pytest.fixture
def replay_server_env() -> dict[str, str]:
    return {"STRIDE_PRIOR_REFRESH_POLL_S": "0"}  # the replay asks for every snapshot itself


@pytest.mark.slow
@on_sqlite
def test_regression_personalizing_cell_has_zero_mismatches(replay_server: ServerProcess) -> None:
    """The knowledge gradient over the regression oracle's pooled coefficients (indicator arm
    effects relative to C, one lag, "identified" coefficients: the stacked prior from day 2),
    heterogeneous pattern-simulator players enrolled over 4 days (so that later players start on a
    prior). Cohorts that start together are checked against the single-player path in
    tests/core/test_pooling_regression.py and tests/sim/test_sim_pooled.py."""
    sim = simulator("pattern", heterogeneity=0.2)
    replayed = [personalized_cell("kg:reg-indicator-l1", sim)]
    doc = replay_matching_the_engine(replay_server, replayed, 4, SEED, enroll_days=4)
    config = doc["cells"][0]["config"]
    assert config["pooling"]["coefficients"] == "identified" and config["oracle"]["reference_arm"] == 2
