"""The decisions' distribution columns (revision 0003_decision_distribution) with data present:
decisions made before it keep NULL and the API says so; a downgrade drops only the two columns;
upgrading again serves old and new decisions alike. SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any

from alembic import command
from fastapi.testclient import TestClient

from app.db.migrate import alembic_config
from app.main import create_app
from tests.migrations.db import columns, execute, rows
from tests.service.conftest import ADMIN, PAPER_ARMS, make_settings

REVISION, BEFORE = "0003_decision_distribution", "0002_date_window_voids"
NOW = "2025-01-01 00:00:00"
OLD_DECISIONS = [  # (id, day, date, arm, propensity, forced, steps) of a player decided before 0002
    ("dec_old_1", 1, "2025-01-01", 2, 1 / 3, True, 5100),
    ("dec_old_2", 2, "2025-01-02", 0, 0.5, True, None),
    ("dec_old_3", 3, "2025-01-03", 1, 1.0, True, 4800),
]


def _populate_before(url: str) -> None:
    """An experiment (a config as stored before min_propensity existed), a player, three decisions."""
    config = {"arms": PAPER_ARMS, "strategy": {"kind": "ucbt"}, "oracle": {"kind": "mean"}, "forced_pulls": 1, "seed": 4}
    statements: list[tuple[str, dict[str, Any]]] = [
        ("INSERT INTO experiments (id, name, current_version, created_at, updated_at) VALUES (1, 'old', 1, :t, :t)",
         {"t": NOW}),
        ("INSERT INTO experiment_versions (experiment_id, version, config, created_at) VALUES (1, 1, :c, :t)",
         {"c": json.dumps(config), "t": NOW}),
        ("INSERT INTO players (id, experiment_id, external_id, created_at) VALUES (1, 1, 'p', :t)", {"t": NOW}),
    ]
    for id_, day, date, arm, p, forced, steps in OLD_DECISIONS:
        statements.append((
            "INSERT INTO decisions (id, player_id, day, date, arm_index, propensity, forced, config_version, steps, "
            "created_at, rewarded_at) VALUES (:id, 1, :day, :date, :arm, :p, :forced, 1, :steps, :t, :rt)",
            {"id": id_, "day": day, "date": dt.date.fromisoformat(date), "arm": arm, "p": p, "forced": forced,
             "steps": steps, "t": NOW, "rt": NOW if steps is not None else None},
        ))
    execute(url, statements)


_OLD_COLUMNS = "SELECT id, day, date, arm_index, propensity, forced, config_version, steps FROM decisions ORDER BY id"


def _serve(url: str, tmp_path: Path) -> TestClient:
    return TestClient(create_app(make_settings(url, tmp_path, migrate_on_startup=False)))


def test_upgrade_keeps_null_downgrade_drops_only_the_columns(empty_url: str, tmp_path: Path) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, BEFORE)
    _populate_before(empty_url)
    before = rows(empty_url, _OLD_COLUMNS)
    assert len(before) == 3

    command.upgrade(cfg, REVISION)
    assert {"probabilities", "reason"} <= columns(empty_url, "decisions")
    assert rows(empty_url, _OLD_COLUMNS) == before
    assert rows(empty_url, "SELECT probabilities, reason FROM decisions") == [(None, None)] * 3
    command.upgrade(cfg, "head")

    with _serve(empty_url, tmp_path) as c:
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        assert c.get("/experiments/1", headers=ADMIN).json()["min_propensity"] == 0.0  # an old config: the default
        old = c.get("/players/p/history", headers=key).json()["items"]
        assert [(d["decision_id"], d["probabilities"], d["reason"]) for d in old] == [
            (d[0], None, None) for d in OLD_DECISIONS
        ]
        assert [d["propensity"] for d in old] == [d[4] for d in OLD_DECISIONS]
        new = c.post("/players/p/next-arm", json={"date": "2025-01-04"}, headers=key).json()
        assert new["day"] == 4 and len(new["probabilities"]) == 3 and new["reason"] is not None
        replayed = c.post("/players/p/next-arm", json={"date": "2025-01-02"}, headers=key).json()
        assert replayed["decision_id"] == "dec_old_2" and replayed["probabilities"] is None

    with_new = rows(empty_url, _OLD_COLUMNS)
    command.downgrade(cfg, BEFORE)  # with data present
    assert not {"probabilities", "reason"} & columns(empty_url, "decisions")
    assert rows(empty_url, _OLD_COLUMNS) == with_new  # every other value of all four decisions kept
    assert rows(empty_url, "SELECT count(*) FROM api_keys")[0][0] == 1

    command.upgrade(cfg, "head")
    assert rows(empty_url, _OLD_COLUMNS) == with_new
    assert rows(empty_url, "SELECT probabilities, reason FROM decisions") == [(None, None)] * 4
    with _serve(empty_url, tmp_path) as c:
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        items = c.get("/players/p/history", headers=key).json()["items"]
        assert [d["probabilities"] for d in items] == [None] * 4
        fifth = c.post("/players/p/next-arm", json={"date": "2025-01-05"}, headers=key).json()
        assert fifth["day"] == 5 and fifth["probabilities"] is not None
        assert c.get("/players/p/history", headers=key).json()["items"][-1] == fifth
