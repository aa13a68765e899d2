"""The prior snapshots revision (0004_prior_snapshots) with data present: decisions made before
it read prior_snapshot_id NULL; a downgrade drops the table and the two columns and nothing else;
upgrading again serves old decisions and pooled new ones. SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest
from alembic import command
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.exc import IntegrityError

from app.db.migrate import alembic_config
from app.main import create_app
from tests.migrations.db import columns, rows, tables
from tests.service.conftest import ADMIN, PAPER_ARMS, make_settings

REVISION, BEFORE = "0004_prior_snapshots", "0003_decision_distribution"
NOW = dt.datetime(2025, 1, 1, tzinfo=dt.UTC)


def _populate_before(url: str) -> None:
    """A pooled-to-be experiment (a config stored before pooling existed), 4 players x 6 days,
    every decision rewarded, one of them voided; all as revision 0003 stored them."""
    config = {"arms": PAPER_ARMS, "strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"}, "forced_pulls": 1,
              "seed": 4, "min_propensity": 0.0}
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO experiments (id, name, current_version, created_at, updated_at, calendar) "
                          "VALUES (1, 'old', 1, :t, :t, 'virtual')"), {"t": NOW})
        conn.execute(text("INSERT INTO experiment_versions (experiment_id, version, config, created_at) "
                          "VALUES (1, 1, :c, :t)"), {"c": json.dumps(config), "t": NOW})
        for p in range(1, 5):
            conn.execute(text("INSERT INTO players (id, experiment_id, external_id, created_at) VALUES (:p, 1, :x, :t)"),
                         {"p": p, "x": f"p{p}", "t": NOW})
            for day in range(1, 7):
                conn.execute(text(
                    "INSERT INTO decisions (id, player_id, day, date, arm_index, propensity, forced, config_version, "
                    "steps, created_at, rewarded_at, probabilities, reason) VALUES (:id, :p, :d, :date, :a, 0.5, "
                    ":f, 1, :s, :t, :t, :pr, 'sample')"),
                    {"id": f"dec_{p}_{day}", "p": p, "d": day, "date": dt.date(2025, 1, day), "a": (p + day) % 3,
                     "f": False, "s": 3000 + 500 * p + 300 * ((p + day) % 3) + 37 * day, "t": NOW,
                     "pr": json.dumps([0.25, 0.25, 0.5])})
        conn.execute(text(
            "INSERT INTO voided_decisions (id, player_id, day, date, arm_index, propensity, forced, config_version, "
            "created_at, voided_at, voided_by) VALUES ('dec_void', 1, 7, :date, 0, 0.5, false, 1, :t, :t, 'admin')"),
            {"date": dt.date(2025, 1, 9), "t": NOW})
    engine.dispose()


_OLD = "SELECT id, player_id, day, date, arm_index, propensity, forced, config_version, steps, reason FROM decisions ORDER BY id"


def _serve(url: str, tmp_path: Path) -> TestClient:
    return TestClient(create_app(make_settings(url, tmp_path, migrate_on_startup=False, prior_refresh_poll_s=0)))


@pytest.mark.slow
def test_upgrade_with_data_then_downgrade_drops_only_the_snapshots(empty_url: str, tmp_path: Path) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, BEFORE)
    _populate_before(empty_url)
    before = rows(empty_url, _OLD)
    voided = rows(empty_url, "SELECT id, player_id, day FROM voided_decisions")

    command.upgrade(cfg, REVISION)
    assert "prior_snapshots" in tables(empty_url)
    assert "prior_snapshot_id" in columns(empty_url, "decisions") & columns(empty_url, "voided_decisions")
    assert rows(empty_url, _OLD) == before
    assert rows(empty_url, "SELECT DISTINCT prior_snapshot_id FROM decisions") == [(None,)]
    assert rows(empty_url, "SELECT prior_snapshot_id FROM voided_decisions") == [(None,)]
    command.upgrade(cfg, "head")

    with _serve(empty_url, tmp_path) as c:
        assert c.get("/experiments/1", headers=ADMIN).json()["pooling"] is None  # an old config: off
        r = c.patch("/experiments/1", json={"pooling": {"kind": "empirical_bayes"}}, headers=ADMIN)
        assert r.status_code == 200 and r.json()["version"] == 2
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        old = c.get("/players/p1/history", headers=key).json()["items"]
        assert [d["prior_snapshot_id"] for d in old] == [None] * 6
        snap = c.post("/experiments/1/priors", headers=ADMIN).json()
        assert snap["pooled"] and snap["observations"] == 24 and snap["players"] == 4  # the old decisions' data
        new = c.post("/players/p1/next-arm", json={"date": "2025-01-07"}, headers=key).json()
        assert new["day"] == 7 and new["prior_snapshot_id"] == snap["id"]

    # The UNIQUE (experiment, version, period) holds in the database itself.
    engine = create_engine(empty_url)
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("INSERT INTO prior_snapshots (experiment_id, config_version, period, cutoff, params, "
                          "players, observations, created_at) SELECT experiment_id, config_version, period, cutoff, "
                          "params, players, observations, created_at FROM prior_snapshots"))
    engine.dispose()

    with_new = rows(empty_url, _OLD)
    command.downgrade(cfg, BEFORE)  # with snapshots and pooled decisions present
    assert "prior_snapshots" not in tables(empty_url)
    assert "prior_snapshot_id" not in columns(empty_url, "decisions") | columns(empty_url, "voided_decisions")
    assert rows(empty_url, _OLD) == with_new  # every other value of all 25 decisions kept
    assert rows(empty_url, "SELECT id, player_id, day FROM voided_decisions") == voided

    command.upgrade(cfg, "head")
    assert rows(empty_url, _OLD) == with_new
    assert rows(empty_url, "SELECT count(*) FROM prior_snapshots") == [(0,)]
    with _serve(empty_url, tmp_path) as c:
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        items = c.get("/players/p1/history", headers=key).json()["items"]
        assert [d["prior_snapshot_id"] for d in items] == [None] * 7  # the link went with the table
        fifth = c.post("/players/p1/next-arm", json={"date": "2025-01-08"}, headers=key).json()
        assert fifth["day"] == 8 and fifth["prior_snapshot_id"] is None  # no snapshot yet: unpooled
