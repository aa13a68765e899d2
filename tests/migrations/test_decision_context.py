"""The decision context revision (0007_decision_context) with data present: decisions without a
context store NULL (as every decision made before the revision reads); a downgrade drops the
column and nothing else; upgrading again serves the old decisions (folded with every feature
missing) and stores new contexts. SQLite and PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from fastapi.testclient import TestClient

from app.db.migrate import alembic_config
from app.main import create_app
from tests.migrations.db import columns, rows
from tests.service.conftest import ADMIN, experiment_body, make_settings

REVISION, BEFORE = "0007_decision_context", "0006_field_realities"
ORACLE = {"kind": "regression", "lags": 1, "ridge": 0.01, "arm_effects": "indicator",
          "context": [{"name": "weekend", "kind": "binary", "missing": False}]}
_ALL = ("SELECT id, player_id, day, date, arm_index, propensity, forced, config_version, steps, reason, "
        "CAST(probabilities AS TEXT) FROM decisions ORDER BY id")


def _serve(url: str, tmp_path: Path) -> TestClient:
    return TestClient(create_app(make_settings(url, tmp_path, migrate_on_startup=False, prior_refresh_poll_s=0)))


@pytest.mark.slow
def test_downgrade_drops_only_the_context_and_upgrading_again_serves(empty_url: str, tmp_path: Path) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, BEFORE)
    assert "context" not in columns(empty_url, "decisions")
    command.upgrade(cfg, REVISION)
    assert "context" in columns(empty_url, "decisions") & columns(empty_url, "voided_decisions")
    with _serve(empty_url, tmp_path) as c:  # decisions without a context store NULL, as older ones read
        assert c.post("/experiments", json=experiment_body("ctx", oracle=ORACLE), headers=ADMIN).status_code == 201
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        for day in (1, 2, 3, 4):
            body = {"date": f"2025-01-0{day}"} | ({"context": {"weekend": True}} if day == 4 else {})
            d = c.post("/players/p/next-arm", json=body, headers=key).json()
            assert c.post("/players/p/rewards", json={"decision_id": d["decision_id"], "steps": 100 * day},
                          headers=key).status_code == 201
    assert rows(empty_url, "SELECT day, context FROM decisions ORDER BY day") == [
        (1, None), (2, None), (3, None), (4, '{"weekend": true}')]
    kept = rows(empty_url, _ALL)
    command.downgrade(cfg, BEFORE)
    assert "context" not in columns(empty_url, "decisions") | columns(empty_url, "voided_decisions")
    assert rows(empty_url, _ALL) == kept
    command.upgrade(cfg, "head")
    assert rows(empty_url, _ALL) == kept
    with _serve(empty_url, tmp_path) as c:
        key = {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}
        items = c.get("/players/p/history", headers=key).json()["items"]
        assert [d["context"] for d in items] == [None] * 4  # the context went with the column
        new = c.post("/players/p/next-arm", json={"date": "2025-01-05", "context": {"weekend": False}}, headers=key)
        assert new.status_code == 201 and new.json()["day"] == 5 and new.json()["context"] == {"weekend": False}
