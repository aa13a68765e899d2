"""The roles and audit revision (0005_roles_audit) with data present: admin and client keys made
before it keep working with their roles and no expiry; the new role and scope checks hold in the
database; a downgrade refuses while manager or analyst keys exist, then drops the audit log and
the expiry and nothing else; upgrading again works. SQLite and PostgreSQL."""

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
from app.services.keys import hash_key
from tests.migrations.db import columns, execute, rows, tables
from tests.service.conftest import ADMIN, PAPER_ARMS, make_settings

REVISION, BEFORE = "0005_roles_audit", "0004_prior_snapshots"
NOW = dt.datetime(2025, 1, 1, tzinfo=dt.UTC)
OLD_ADMIN = "sta_0123456789ab_oldadminsecret"
OLD_CLIENT = "stc_ba9876543210_oldclientsecret"
_KEY = ("INSERT INTO api_keys (id, prefix, key_hash, role, experiment_id, label, created_at) "
        "VALUES (:id, :prefix, :h, :role, :e, 'old', :t)")


def _populate_before(url: str) -> None:
    config = {"arms": PAPER_ARMS, "strategy": {"kind": "egreedy", "epsilon": 0.1}, "oracle": {"kind": "mean"},
              "forced_pulls": 0, "seed": 4, "min_propensity": 0.0}
    execute(url, [
        ("INSERT INTO experiments (id, name, current_version, created_at, updated_at, calendar) "
         "VALUES (1, 'old', 1, :t, :t, 'virtual')", {"t": NOW}),
        ("INSERT INTO experiment_versions (experiment_id, version, config, created_at) VALUES (1, 1, :c, :t)",
         {"c": json.dumps(config), "t": NOW}),
        (_KEY, {"id": "key_0123456789ab", "prefix": "sta_0123456789ab", "h": hash_key(OLD_ADMIN), "role": "admin",
                "e": None, "t": NOW}),
        (_KEY, {"id": "key_ba9876543210", "prefix": "stc_ba9876543210", "h": hash_key(OLD_CLIENT), "role": "client",
                "e": 1, "t": NOW}),
    ])


def _serve(url: str, tmp_path: Path) -> TestClient:
    return TestClient(create_app(make_settings(url, tmp_path, migrate_on_startup=False, prior_refresh_poll_s=0)))


_KEYS = "SELECT id, prefix, key_hash, role, experiment_id, label FROM api_keys ORDER BY id"


def test_upgrade_with_keys_then_downgrade_drops_only_roles_and_audit(empty_url: str, tmp_path: Path) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, BEFORE)
    _populate_before(empty_url)
    keys_before = rows(empty_url, _KEYS)

    command.upgrade(cfg, REVISION)
    assert "audit_log" in tables(empty_url) and "expires_at" in columns(empty_url, "api_keys")
    assert rows(empty_url, _KEYS) == keys_before
    assert rows(empty_url, "SELECT DISTINCT expires_at FROM api_keys") == [(None,)]
    command.upgrade(cfg, "head")

    with _serve(empty_url, tmp_path) as c:
        admin, client = {"Authorization": f"Bearer {OLD_ADMIN}"}, {"Authorization": f"Bearer {OLD_CLIENT}"}
        assert c.get("/key", headers=admin).json()["role"] == "admin"
        me = c.get("/key", headers=client).json()
        assert me["role"] == "client" and me["experiment_id"] == 1 and me["expires_at"] is None
        assert c.post("/players/p1/next-arm", json={"date": "2025-01-02"}, headers=client).status_code == 201
        assert c.patch("/experiments/1", json={"seed": 5}, headers=admin).json()["version"] == 2
        assert c.post("/experiments/1/keys", json={"role": "analyst"}, headers=ADMIN).status_code == 201
        audit = c.get("/experiments/1/audit", headers=admin).json()
        assert [(i["key_id"], i["action"]) for i in audit["items"]] == [
            ("key_0123456789ab", "experiment.update"), ("STRIDE_ADMIN_KEY", "key.create")]

    # The role and scope checks hold in the database itself.
    engine = create_engine(empty_url)
    for role, experiment in (("manager", None), ("client", None), ("admin", 1), ("owner", 1)):
        with pytest.raises(IntegrityError), engine.begin() as conn:
            conn.execute(text(_KEY), {"id": f"key_{role}", "prefix": f"x_{role}", "h": "0", "role": role,
                                      "e": experiment, "t": NOW})
    with engine.begin() as conn:  # an analyst key of every experiment is allowed
        conn.execute(text(_KEY), {"id": "key_all", "prefix": "stn_all", "h": "0", "role": "analyst", "e": None,
                                  "t": NOW})
    engine.dispose()

    with pytest.raises(RuntimeError, match="manager or analyst keys exist"):
        command.downgrade(cfg, BEFORE)
    assert "audit_log" in tables(empty_url)  # nothing dropped
    execute(empty_url, [("DELETE FROM api_keys WHERE role = 'analyst'", {})])
    keys_now = rows(empty_url, _KEYS)
    command.downgrade(cfg, BEFORE)
    assert "audit_log" not in tables(empty_url) and "expires_at" not in columns(empty_url, "api_keys")
    assert rows(empty_url, _KEYS) == keys_now
    assert rows(empty_url, "SELECT count(*) FROM decisions") == [(1,)]
    engine = create_engine(empty_url)
    with pytest.raises(IntegrityError), engine.begin() as conn:  # the two-role check is back
        conn.execute(text(_KEY), {"id": "key_m", "prefix": "stm_m", "h": "0", "role": "manager", "e": 1, "t": NOW})
    engine.dispose()

    command.upgrade(cfg, "head")
    with _serve(empty_url, tmp_path) as c:
        assert c.get("/experiments/1/audit", headers=ADMIN).json()["total"] == 0
        r = c.post("/experiments/1/keys", json={"role": "manager"}, headers=ADMIN)
        assert r.status_code == 201
        assert c.get("/experiments/1", headers={"Authorization": f"Bearer {r.json()['key']}"}).status_code == 200
