"""Schemathesis with all four phases (stateful on), positive and negative data, on
both databases: zero server errors, every non-2xx is problem+json, every response matches the
schema. Five examples per operation here (every phase still runs: about 1,900 cases over both
keys); the full run (200+ examples per operation) is scripts/reliability/run_full.sh."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from sim.harness.backends import Backend
from sim.harness.fuzz import run_schemathesis

pytest.importorskip("schemathesis")


@pytest.mark.slow
def test_schemathesis_finds_nothing(backend: Backend, tmp_path: Path) -> None:
    r = run_schemathesis(backend.url, tmp_path, max_examples=5)
    for scope in ("client", "admin"):
        s = r[scope]
        assert s["exit_code"] == 0, s["report_tail"]
        assert s["unique_failures"] == 0
        assert s["operations_tested"] and s["operations_tested"] >= (5 if scope == "client" else 9), s
        assert s["test_cases"] and s["test_cases"] > 100, s
    assert r["server_log_5xx"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)  # the key's role check is the app's
def test_schemathesis_with_an_analyst_key_writes_nothing(backend: Backend, tmp_path: Path) -> None:
    """The experiment operations with a read-only analyst key: no server error, no write answered
    2xx (the no_write_succeeds check), and the database shows no write made with the key."""
    r = run_schemathesis(backend.url, tmp_path, max_examples=3, scopes=("analyst",))
    s = r["analyst"]
    assert s["exit_code"] == 0, s["report_tail"]
    assert s["unique_failures"] == 0
    assert s["operations_tested"] and s["operations_tested"] >= 10, s
    assert r["server_log_5xx"] == 0
    engine = create_engine(backend.url)
    with engine.connect() as conn:
        analyst_rows = conn.execute(text("SELECT count(*) FROM audit_log WHERE role = 'analyst'")).scalar_one()
        actions = conn.execute(text("SELECT role, action FROM audit_log WHERE experiment_id = :e ORDER BY id"),
                               {"e": r["experiment_id"]}).all()
        versions = conn.execute(text("SELECT current_version FROM experiments WHERE id = :e"),
                                {"e": r["experiment_id"]}).scalar_one()
    engine.dispose()
    assert analyst_rows == 0
    # the experiment and its client and analyst keys, made by the admin key; nothing after
    assert [tuple(x) for x in actions] == [("admin", "experiment.create"), ("admin", "key.create"),
                                           ("admin", "key.create")]
    assert versions == 1
