"""Fixtures for the replay tests: the app in process (ASGI transport) on a SQLite file migrated
to head by the app's own start-up, and a helper to run a coroutine against it; and a uvicorn
process on loopback over a SQLite file or a fresh PostgreSQL database (``replay_server``)."""

from __future__ import annotations

import asyncio
import os
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import pytest

from app.main import create_app
from app.settings import Settings
from sim.engine import Cell
from sim.harness.postgres import temporary_database
from sim.harness.server import ServerProcess
from sim.replay.client import StrideClient
from sim.replay.run import run_replay

ADMIN_KEY = "replay-test-admin-key"
T = TypeVar("T")

InProcess = Callable[[Callable[[StrideClient], Awaitable[T]]], T]


async def _with_app(db: Path, fn: Callable[[StrideClient], Awaitable[Any]], concurrency: int) -> Any:
    app = create_app(Settings(database_url=f"sqlite:///{db}", admin_key=ADMIN_KEY, data_dir=db.parent))
    # ASGITransport does not run the lifespan; run it here (it migrates the database to head).
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with StrideClient("http://stride.test", key=ADMIN_KEY, transport=transport,
                                concurrency=concurrency) as client:
            return await fn(client)


@pytest.fixture
def inprocess(tmp_path: Path) -> Iterator[InProcess[Any]]:
    """``inprocess(fn)`` runs ``await fn(client)`` against a fresh in-process server."""

    def run(fn: Callable[[StrideClient], Awaitable[T]], concurrency: int = 16) -> T:
        return asyncio.run(_with_app(tmp_path / "stride.db", fn, concurrency))  # type: ignore[no-any-return]

    yield run


@pytest.fixture
def replay_server_env() -> dict[str, str]:
    """Extra STRIDE_* settings of ``replay_server`` (override in a module)."""
    return {}


# A replay test that proves what the database does not change (the decisions' bits) runs on one
# database: ``on_sqlite`` or ``on_postgres`` overrides ``replay_server``'s two params. The suite
# keeps PostgreSQL replays (the floored and Thompson cells, the pooled snapshots) beside the
# SQLite ones, and every service test runs on both databases.
on_sqlite = pytest.mark.parametrize("replay_server", ["sqlite"], indirect=True)
on_postgres = pytest.mark.parametrize("replay_server", [pytest.param("postgres", marks=pytest.mark.postgres)],
                                      indirect=True)


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def replay_server(request: pytest.FixtureRequest, replay_server_env: dict[str, str]) -> Iterator[ServerProcess]:
    """A uvicorn process (the replay tools' own launcher) on a SQLite file, and on a fresh database
    of the PostgreSQL server of STRIDE_TEST_POSTGRES_URL (skipped without it)."""
    if request.param == "sqlite":
        with ServerProcess(env=replay_server_env) as s:
            yield s
        return
    url = os.environ.get("STRIDE_TEST_POSTGRES_URL")
    if not url:
        pytest.skip("PostgreSQL tests need STRIDE_TEST_POSTGRES_URL (scripts/test.sh sets it)")
    with temporary_database(url, "stride_replay") as db, ServerProcess(db, env=replay_server_env) as s:
        yield s


def replay_matching_the_engine(server: ServerProcess, cells: list[Cell], n_players: int, seed: int,
                               enroll_days: int = 1) -> dict[str, Any]:
    """Replay ``cells`` through ``server`` and check the result document: no failures, and every
    decision equal to the engine's (arm, propensity, probabilities, reason, reward) and to the
    core's recomputation. Returns the document for the caller's own checks."""

    async def go() -> dict[str, Any]:
        async with StrideClient(server.url, key=server.admin_key, concurrency=8) as client:
            return await run_replay(client, cells, n_players=n_players, seed=seed, progress=False,
                                    enroll_days=enroll_days)

    doc = asyncio.run(go())
    assert doc["failures"] == []
    n = len(cells) * n_players * 70
    assert doc["equivalence"] == {
        "decisions": n, "mismatches": 0, "propensity_mismatches": 0, "probability_mismatches": 0,
        "reason_mismatches": 0, "reward_mismatches": 0,
    }
    assert doc["core_check"] == {"decisions": n, "mismatches": 0}
    return doc
