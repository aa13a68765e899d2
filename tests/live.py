"""Fixtures of the tests against a live server process: each module runs against a real uvicorn
server process on SQLite (a file in tmp, migrated to head with Alembic) and on PostgreSQL (a fresh
database per module on the server of STRIDE_TEST_POSTGRES_URL; skipped with the reason where none
answers). A folder's conftest.py imports the fixtures it uses from here."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from sim.harness.api import LiveServer
from sim.harness.backends import Backend, postgres_backend, sqlite_backend
from sim.harness.postgres import unavailable


def make_backend(kind: str, tmp_path_factory: pytest.TempPathFactory, prefix: str) -> Backend:
    if kind == "sqlite":
        return sqlite_backend(tmp_path_factory.mktemp(prefix))
    reason = unavailable()
    if reason is not None:
        pytest.skip(reason)
    return postgres_backend(prefix)


@pytest.fixture(scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Backend]:
    prefix = "rel_" + request.module.__name__.rsplit(".", 1)[-1].removeprefix("test_")
    b = make_backend(request.param, tmp_path_factory, prefix)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    """Extra STRIDE_* settings of the module's server (override in a module)."""
    return {}


@pytest.fixture(scope="module")
def server(backend: Backend, server_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory
           ) -> Iterator[LiveServer]:
    logdir = tmp_path_factory.mktemp("server")
    # These modules check what the service answers, not when it sheds load: the event-loop lag
    # shedding is off (a loaded machine's lag would turn a correct answer into a 503); the shedding
    # has tests of its own (tests/limits/test_middleware.py, tests/replay/test_load.py).
    s = LiveServer(backend.url, logdir / "server.log", env={"STRIDE_SHED_LAG_MS": "0", **server_env})
    s.start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def api(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        yield c
