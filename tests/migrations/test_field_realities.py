"""The field realities revision (0006_field_realities) with data present: decisions made before
it read available_arms NULL (every arm), delivered NULL (not reported) and plan_id NULL (live); a
downgrade drops the plans table and the columns and nothing else; upgrading again serves the old
decisions, restricted new ones, delivery reports and plans. SQLite and PostgreSQL.

The revision it follows is read from the script itself (the chain is set in one line there)."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.script import ScriptDirectory
from fastapi.testclient import TestClient

from app.db.migrate import alembic_config
from app.main import create_app
from tests.migrations.db import columns, rows, tables
from tests.service.conftest import ADMIN, experiment_body, make_settings

REVISION = "0006_field_realities"

_ALL = ("SELECT d.id, d.player_id, d.day, d.date, d.arm_index, d.propensity, d.forced, d.config_version, d.steps, "
        "d.reason, CAST(d.probabilities AS TEXT) FROM decisions d ORDER BY d.id")


def _before(url: str) -> str:
    script = ScriptDirectory.from_config(alembic_config(url)).get_revision(REVISION)
    assert script is not None and isinstance(script.down_revision, str)
    return script.down_revision


def _serve(url: str, tmp_path: Path) -> TestClient:
    return TestClient(create_app(make_settings(url, tmp_path, migrate_on_startup=False, prior_refresh_poll_s=0)))


def _key(c: TestClient) -> dict[str, str]:
    return {"Authorization": f"Bearer {c.post('/experiments/1/keys', headers=ADMIN).json()['key']}"}


@pytest.mark.slow
def test_upgrade_with_data_then_downgrade_drops_only_the_new_columns(empty_url: str, tmp_path: Path) -> None:
    cfg = alembic_config(empty_url)
    before = _before(empty_url)
    command.upgrade(cfg, before)
    command.upgrade(cfg, "head")
    new_columns = {"available_arms", "delivered", "delivered_at", "plan_id"}
    assert new_columns <= columns(empty_url, "decisions") & columns(empty_url, "voided_decisions")
    with _serve(empty_url, tmp_path) as c:
        assert c.post("/experiments", json=experiment_body("field"), headers=ADMIN).status_code == 201
        key = _key(c)
        for day, available in enumerate([None, ["A", "C"], ["B"], None], start=1):
            body = {"date": f"2025-01-0{day}"} | ({} if available is None else {"available_arms": available})
            d = c.post("/players/p/next-arm", json=body, headers=key).json()
            assert d["available_arms"] == available
            assert c.post("/players/p/rewards", json={"decision_id": d["decision_id"], "steps": 100 * day},
                          headers=key).status_code == 201
            if day % 2:
                assert c.post(f"/players/p/decisions/{d['decision_id']}/delivery", json={"delivered": day == 1},
                              headers=key).status_code == 201
        plan = c.post("/players/p/plan", json={"start_date": "2025-01-05", "days": 2}, headers=key).json()
        recorded = c.post("/players/p/next-arm", json={"date": "2025-01-05", "plan_id": plan["plan_id"]},
                          headers=key).json()
        assert recorded["reason"] == "plan"
    assert "plans" in tables(empty_url)
    assert rows(empty_url, "SELECT day, CAST(available_arms AS TEXT) FROM decisions WHERE day < 5 ORDER BY day") == [
        (1, None), (2, "[0, 2]"), (3, "[1]"), (4, None)]
    assert [bool(r[0]) if r[0] is not None else None for r in rows(
        empty_url, "SELECT delivered FROM decisions ORDER BY day")] == [True, None, False, None, None]
    kept = rows(empty_url, _ALL)

    command.downgrade(cfg, before)
    assert not new_columns & (columns(empty_url, "decisions") | columns(empty_url, "voided_decisions"))
    assert "plans" not in tables(empty_url)
    assert rows(empty_url, _ALL) == kept

    command.upgrade(cfg, "head")
    assert rows(empty_url, _ALL) == kept
    with _serve(empty_url, tmp_path) as c:
        key = _key(c)
        items = c.get("/players/p/history", headers=key).json()["items"]
        assert [d["available_arms"] for d in items] == [None] * 5  # the sets went with the column
        assert [d["delivered"] for d in items] == [None] * 5
        assert [d["plan_id"] for d in items] == [None] * 5 and items[4]["reason"] == "plan"
        new = c.post("/players/p/next-arm", json={"date": "2025-01-06", "available_arms": ["C"]}, headers=key).json()
        assert new["day"] == 6 and new["available_arms"] == ["C"] and new["arm"]["name"] == "C"
        assert c.post("/players/p/plan", json={"start_date": "2025-01-07", "days": 3}, headers=key).status_code == 201
        assert c.post(f"/players/p/decisions/{new['decision_id']}/delivery", json={"delivered": False},
                      headers=key).status_code == 201
