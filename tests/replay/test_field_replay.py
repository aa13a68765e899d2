"""The replay's field mode through a live server (uvicorn on loopback) on SQLite (the field
endpoints on both databases are tests/service/test_delivery.py's, test_plans.py's and
test_available.py's):
unavailable arms, undelivered decisions (learnt and ignored) and offline spells with plans
recorded afterwards. Every decision equals the engine's field model and the core's recomputation
on its own basis, and every reward, delivery report and plan use is read back."""

from __future__ import annotations

import dataclasses

import pytest

from sim.engine import Cell
from sim.experiments import cell, simulator
from sim.field import Field
from sim.harness.server import ServerProcess
from tests.replay.conftest import on_sqlite, replay_matching_the_engine

PLAYERS = 3
SEED = 20261219
FIELD = Field(unavailable=(0.2, 0.1, 0.3), undelivered=0.15, ignore_undelivered=True, offline_share=0.1, spell_days=3)


def cells() -> list[Cell]:
    return [
        dataclasses.replace(cell("egreedy_reg", simulator("stationary"), False, min_propensity=0.05), field=FIELD),
        dataclasses.replace(cell("thompson", simulator("pattern"), True),
                            field=dataclasses.replace(FIELD, ignore_undelivered=False, spell_days=5)),
    ]


@pytest.mark.slow
@on_sqlite
def test_field_replay_has_zero_mismatches_and_loses_nothing(replay_server: ServerProcess) -> None:
    doc = replay_matching_the_engine(replay_server, cells(), PLAYERS, SEED)
    exercised = doc["faults"]["exercised"]
    assert exercised["plans"] > 0 and exercised["planned_decisions"] >= exercised["plans"]
    assert exercised["restricted_decisions"] > 0 and exercised["undelivered"] > 0
    assert exercised["delivery_reports"] == len(cells()) * PLAYERS * 70
