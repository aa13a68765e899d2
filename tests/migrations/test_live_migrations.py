"""Migrations with data present, on both databases.

Upgrade from empty to head; put data in through the API; then for every revision step from the
head down to base: downgrade one step with the data present, check the schema, upgrade back to
head, check no drift between the models and the migrated schema, that rows not dropped by the
step survived (every step above base), and that the service starts and serves again."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import httpx
import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import create_engine, inspect, text

from app.db.migrate import alembic_config, head_revision
from app.db.models import Base
from sim.harness.api import START_DATE, LiveServer, bearer, create_experiment, egreedy_experiment
from tests.live import make_backend

TABLES = ("experiments", "experiment_versions", "api_keys", "players", "decisions")


def _counts(url: str) -> dict[str, int]:
    engine = create_engine(url)
    try:
        names = set(inspect(engine).get_table_names())
        with engine.connect() as conn:
            return {t: int(conn.execute(text(f"SELECT count(*) FROM {t}")).scalar_one()) for t in TABLES if t in names}
    finally:
        engine.dispose()


def _drift(url: str) -> list:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
            return list(compare_metadata(ctx, Base.metadata))
    finally:
        engine.dispose()


def _populate(server: LiveServer, tag: str, players: int = 3, days: int = 4) -> None:
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        _, key, _ = create_experiment(api, egreedy_experiment(f"mig-{tag}"))
        for p in range(players):
            for d in range(days):
                date = (START_DATE + dt.timedelta(days=d)).isoformat()
                r = api.post(f"/players/m{p}/next-arm", json={"date": date}, headers=bearer(key))
                assert r.status_code == 201, r.text
                if d % 2 == 0:
                    r = api.post(f"/players/m{p}/rewards", json={"decision_id": r.json()["decision_id"], "steps": 100 + d},
                                 headers=bearer(key))
                    assert r.status_code == 201, r.text
        assert api.get("/readyz").status_code == 200


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_downgrade_and_upgrade_every_step_with_data_present(
    kind: str, tmp_path: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    backend = make_backend(kind, tmp_path_factory, "rel_migrations")  # upgraded from empty to head
    try:
        url = backend.url
        assert _drift(url) == []
        env = {"STRIDE_MIGRATE_ON_STARTUP": "false"}  # the schema comes only from the steps below
        with LiveServer(url, tmp_path / "server.log", env=env) as server:
            _populate(server, "before")
        before = _counts(url)
        assert before["decisions"] == 12 and before["players"] == 3
        script = ScriptDirectory.from_config(alembic_config(url))
        revisions = [r.revision for r in script.walk_revisions()]  # head first
        assert revisions[0] == head_revision()
        cfg = alembic_config(url)
        for i, rev in enumerate(revisions):
            target = revisions[i + 1] if i + 1 < len(revisions) else "base"
            command.upgrade(cfg, rev)
            command.downgrade(cfg, target)  # with data present
            after_down = _counts(url)
            if target == "base":
                assert set(after_down) == set(), after_down  # every table of ours is gone
            command.upgrade(cfg, "head")
            assert _drift(url) == [], f"drift after {rev} -> {target} -> head"
            survived = _counts(url)
            if target != "base":
                for table, n in after_down.items():
                    assert survived[table] >= n, (rev, table, n, survived[table])
        # The re-created schema serves again, data can be written and read.
        with LiveServer(url, tmp_path / "server2.log", env=env) as server:
            _populate(server, "after")
        engine = create_engine(url)
        with engine.connect() as conn:
            assert MigrationContext.configure(conn).get_current_revision() == head_revision()
        engine.dispose()
    finally:
        backend.close()


@pytest.mark.slow
def test_service_refuses_to_serve_an_unmigrated_database(tmp_path: Path) -> None:
    """readyz says so (503 migrations_pending) when the schema is not at head and start-up
    migration is off; with start-up migration on, the service migrates an empty file itself."""
    url = f"sqlite:///{tmp_path / 'empty.db'}"
    with LiveServer(url, tmp_path / "s1.log", env={"STRIDE_MIGRATE_ON_STARTUP": "false"}) as server:
        r = httpx.get(server.base_url + "/readyz")
        assert r.status_code == 503 and r.headers["content-type"].startswith("application/problem+json")
    with LiveServer(url, tmp_path / "s2.log", env={"STRIDE_MIGRATE_ON_STARTUP": "true"}) as server:
        assert httpx.get(server.base_url + "/readyz").status_code == 200
    assert _drift(url) == []
