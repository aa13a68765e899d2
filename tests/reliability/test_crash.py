"""Kill -9 the server mid-replay on SQLite; stop PostgreSQL (immediate) mid-replay.
The full-size runs (>= 10,000 requests, >= 20 kills) are scripts/reliability/run_full.sh."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.harness.crash import run_pg_outage, run_sqlite_crash
from sim.harness.postgres import PrivateCluster

ZERO = ("lost_decisions", "changed_decisions", "duplicate_decisions", "unacknowledged_extra_decisions",
        "day_sequence_gaps", "lost_rewards", "changed_rewards", "server_errors_5xx_non_503")


def _assert_clean(r: dict) -> None:
    assert r["violations"] == [], r["violations"]
    for k in ZERO:
        assert r[k] == 0, (k, r)
    assert r["acknowledged_decisions"] == r["players"] * r["days"]
    assert r["acknowledged_rewards"] == r["players"] * r["days"]


@pytest.mark.slow
def test_sigkill_mid_replay_loses_no_acknowledged_write(tmp_path: Path) -> None:
    r = run_sqlite_crash(tmp_path, players=8, days=15, kills=3, seed=11)
    print(r)
    _assert_clean(r)
    assert r["kills"] == 3 and r["server_starts"] == 4
    assert r["integrity_ok_after_kills"] == 3 and r["final_integrity"] == "ok"
    # The kills did hit requests in flight (otherwise the test shows nothing).
    assert sum(r["transport_errors"].values()) > 0


@pytest.mark.slow
def test_sigkill_during_plan_recording_loses_nothing_acknowledged(tmp_path: Path) -> None:
    """Players go offline for spells and record the plans they used; every kill lands while a
    plan is being requested or recorded."""
    r = run_sqlite_crash(tmp_path, players=8, days=15, kills=3, seed=13, plan_share=0.3)
    print({k: v for k, v in r.items() if k != "sequence"})
    _assert_clean(r)
    assert r["lost_plan_references"] == 0 and r["planned_decisions"] > 20
    assert r["kills"] == 3 and r["kills_during_plan_calls"] == 3 and r["final_integrity"] == "ok"


@pytest.mark.slow
@pytest.mark.postgres
def test_postgres_outage_answers_503_quickly_and_recovers(tmp_path: Path) -> None:
    reason = PrivateCluster.available()
    if reason:
        pytest.skip(reason)
    r = run_pg_outage(workdir=tmp_path, players=8, days=15, outage_s=2.0, seed=12)
    print(r)
    _assert_clean(r)
    assert r["outages"] == 1 and r["service_restarts"] == 0
    assert r["answers_during_outage"] >= 10
    assert r["non_503_during_outage"] == 0
    assert r["problem_json_during_outage"] == r["answers_during_outage"]
    assert r["outage_latency_ms_max"] < 2000, "answers during the outage must come quickly"
    assert max(r["recovery_s"]) < 10
