"""Fixtures for the service tests: databases built by Alembic on a real SQLite file and on the
real PostgreSQL server (skipped, with the reason shown, where none is reachable)."""

from __future__ import annotations

import datetime as dt
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from sqlalchemy.engine import make_url

from app.api.deps import utc_now
from app.db.migrate import upgrade_head
from app.main import create_app
from app.settings import Settings
from sim.harness.postgres import env_url, temporary_database, unavailable

ADMIN_KEY = "test-admin-key"
ADMIN = {"Authorization": f"Bearer {ADMIN_KEY}"}
BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]

PAPER_ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]


def experiment_body(name: str | None = None, **overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "name": name or f"exp-{uuid.uuid4().hex[:8]}",
        "arms": PAPER_ARMS,
        "strategy": {"kind": "egreedy", "epsilon": 0.11},
        "oracle": {"kind": "regression", "lags": 7},
        "forced_pulls": 1,
        "seed": 0,
        # These tests use fixed dates (2024-...); tests/service/test_dates.py tests the real calendar.
        "calendar": "virtual",
    }
    body.update(overrides)
    return body


# --- PostgreSQL ---------------------------------------------------------------------------------


def _pg_url() -> str:
    url = env_url()
    assert url is not None
    return url


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    """A database migrated to head once per session; each test gets a copy of it."""
    if not env_url():
        pytest.skip("PostgreSQL tests need STRIDE_TEST_POSTGRES_URL (scripts/test.sh sets it)")
    reason = unavailable()
    if reason is not None:
        pytest.skip(reason)
    with temporary_database(_pg_url(), "stride_tmpl") as template_url:
        upgrade_head(template_url)
        yield make_url(template_url).database or ""


@pytest.fixture
def pg_url(pg_template: str) -> Iterator[str]:
    with temporary_database(_pg_url(), "stride_t", template=pg_template) as url:
        yield url


@pytest.fixture
def pg_empty_url(pg_template: str) -> Iterator[str]:
    """A fresh database without any table (for the migration tests)."""
    with temporary_database(_pg_url(), "stride_e") as url:
        yield url


# --- SQLite ---------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("template") / "stride.db"
    upgrade_head(f"sqlite:///{path}")
    return path


@pytest.fixture
def sqlite_url(sqlite_template: Path, tmp_path: Path) -> str:
    path = tmp_path / "data" / "stride.db"
    path.parent.mkdir()
    shutil.copy(sqlite_template, path)
    return f"sqlite:///{path}"


# --- the app ---------------------------------------------------------------------------------------


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest) -> str:
    name = "sqlite_url" if request.param == "sqlite" else "pg_url"
    return str(request.getfixturevalue(name))


def make_settings(db_url: str, tmp_path: Path, **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "database_url": db_url,
        "admin_key": ADMIN_KEY,
        "data_dir": tmp_path / "data",
        "experiments_file": None,
        # The event-loop-lag shedder (tests/limits tests it) off: on a busy machine a test's own
        # work can hold the GIL long enough to look like overload and turn answers into 503s.
        "shed_lag_ms": 0,
    }
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def make_client(db_url: str, tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Start an app (lifespan included) with settings overrides (and ``clock``, the app's now);
    all are closed after the test."""
    opened: list[TestClient] = []

    def factory(clock: Callable[[], dt.datetime] = utc_now, **overrides: Any) -> TestClient:
        app: FastAPI = create_app(make_settings(db_url, tmp_path, **overrides), clock=clock)
        client = TestClient(app)
        client.__enter__()
        opened.append(client)
        return client

    yield factory
    for c in reversed(opened):
        c.__exit__(None, None, None)


@pytest.fixture
def client(make_client: Callable[..., TestClient]) -> TestClient:
    return make_client()


class Api:
    """Small helpers over a TestClient for the common calls."""

    def __init__(self, client: TestClient) -> None:
        self.c = client

    def create_experiment(self, **overrides: Any) -> dict[str, Any]:
        r = self.c.post("/experiments", json=experiment_body(**overrides), headers=ADMIN)
        assert r.status_code == 201, r.text
        return r.json()  # type: ignore[no-any-return]

    def client_key(self, experiment_id: int) -> dict[str, str]:
        r = self.c.post(f"/experiments/{experiment_id}/keys", headers=ADMIN)
        assert r.status_code == 201, r.text
        return {"Authorization": f"Bearer {r.json()['key']}"}

    def experiment_with_key(self, **overrides: Any) -> tuple[int, dict[str, str]]:
        exp = self.create_experiment(**overrides)
        return exp["id"], self.client_key(exp["id"])

    def next_arm(self, key: dict[str, str], player: str, date: str | None = None) -> Any:
        body = {"date": date} if date else None
        return self.c.post(f"/players/{player}/next-arm", json=body, headers=key)

    def reward(self, key: dict[str, str], player: str, decision_id: str, steps: Any, **extra: Any) -> Any:
        return self.c.post(
            f"/players/{player}/rewards", json={"decision_id": decision_id, "steps": steps, **extra}, headers=key
        )


@pytest.fixture
def api(client: TestClient) -> Api:
    return Api(client)


def assert_problem(r: Any, status: int, code: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == status and body["code"] == code, body
    assert body["type"] and body["title"]
    return body  # type: ignore[no-any-return]
