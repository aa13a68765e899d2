"""The probability floor in an experiment's config and the logged distribution of every decision,
through the API on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy import create_engine, text

from app.bandit import REASONS
from app.db import Database
from app.repositories import players as repo
from tests.service.conftest import ADMIN, Api, assert_problem, experiment_body, make_settings

ROOT = Path(__file__).resolve().parents[2]
START = dt.date(2024, 6, 1)


def _count(db_url: str, sql: str) -> int:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(text(sql)).scalar_one())
    finally:
        engine.dispose()


def _play(api: Api, key: dict[str, str], player: str, days: int) -> list[dict[str, Any]]:
    """``days`` decisions of one player, every third reward missing; the next-arm answers."""
    made = []
    for t in range(days):
        r = api.next_arm(key, player, (START + dt.timedelta(days=t)).isoformat())
        assert r.status_code == 201, r.text
        d = r.json()
        made.append(d)
        if t % 3 != 2:
            steps = 4000 + 700 * d["arm"]["index"] + (t * 389) % 1000
            assert api.reward(key, player, d["decision_id"], steps).status_code == 201
    return made


def _assert_distribution(d: dict[str, Any], k: int, floor: float) -> None:
    p = d["probabilities"]
    assert isinstance(p, list) and len(p) == k and all(isinstance(x, float) for x in p), d
    assert abs(math.fsum(p) - 1.0) <= 1e-12, p
    assert p[d["arm"]["index"]] == d["propensity"]  # the same float, not just close
    assert min(p) >= floor - 1e-15, (p, floor)
    assert d["reason"] in REASONS
    assert (d["reason"] == "forced") == d["forced"] or d["reason"] == "floor"


@pytest.mark.parametrize(
    ("strategy", "oracle", "floor"),
    [
        ({"kind": "egreedy", "epsilon": 0.11}, {"kind": "regression", "lags": 7}, 0.0),
        ({"kind": "ucbt"}, {"kind": "mean"}, 0.05),
        ({"kind": "ucb1", "c": 2500}, {"kind": "mean"}, 0.2),
        ({"kind": "thompson"}, {"kind": "regression", "lags": 7}, 0.0),
    ],
    ids=["egreedy_reg", "ucbt-floored", "ucb1-floored", "thompson_reg"],
)
def test_next_arm_and_history_return_the_distribution_and_reason(
    api: Api, strategy: dict[str, Any], oracle: dict[str, Any], floor: float
) -> None:
    exp_id, key = api.experiment_with_key(strategy=strategy, oracle=oracle, min_propensity=floor, forced_pulls=2)
    made = _play(api, key, "p1", 24)
    for d in made:
        _assert_distribution(d, 3, floor)
    reasons = {d["reason"] for d in made}
    assert "forced" in reasons and ({"sample"} if strategy["kind"] == "thompson" else {"exploit", "explore"}) & reasons
    if floor:
        # a UCB strategy's maximisers share 1 - K f (ties aside: one arm), every other arm gets exactly f
        exploit = [d["probabilities"] for d in made if d["reason"] in ("exploit", "floor") and not d["forced"]]
        assert exploit and all(floor in p and all(x in (floor, max(p)) for x in p) for p in exploit)
    # a repeated next-arm answers the same distribution; the history holds exactly what was sent
    again = api.next_arm(key, "p1", START.isoformat()).json()
    assert [again[k] for k in ("decision_id", "probabilities", "reason")] == [
        made[0][k] for k in ("decision_id", "probabilities", "reason")
    ]
    items = api.c.get("/players/p1/history?limit=100", headers=key).json()["items"]
    assert [(i["probabilities"], i["reason"]) for i in items] == [(d["probabilities"], d["reason"]) for d in made]
    recent = api.c.get("/players/p1", headers=key).json()["recent"]  # newest first
    assert recent and [r["probabilities"] for r in recent] == [d["probabilities"] for d in made[::-1][: len(recent)]]
    assert api.c.get(f"/experiments/{exp_id}", headers=ADMIN).json()["min_propensity"] == floor


def test_min_propensity_is_versioned(api: Api) -> None:
    exp = api.create_experiment()
    assert exp["min_propensity"] == 0.0  # the default
    exp_id = exp["id"]
    r = api.c.patch(f"/experiments/{exp_id}", json={"min_propensity": 0.05}, headers=ADMIN)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == 2 and r.json()["min_propensity"] == 0.05
    r = api.c.patch(f"/experiments/{exp_id}", json={"min_propensity": 0.05, "description": "d"}, headers=ADMIN)
    assert r.json()["version"] == 2  # the same value: no new version
    r = api.c.patch(f"/experiments/{exp_id}", json={"min_propensity": 1 / 3}, headers=ADMIN)  # exactly 1/K
    assert r.status_code == 200 and r.json()["version"] == 3 and r.json()["min_propensity"] == 1 / 3
    versions = [api.c.get(f"/experiments/{exp_id}/versions/{v}", headers=ADMIN).json() for v in (1, 2, 3)]
    assert [v["min_propensity"] for v in versions] == [0.0, 0.05, 1 / 3]
    # at f = 1/K every arm has probability 1/K whatever the strategy says
    key = api.client_key(exp_id)
    d = api.next_arm(key, "p", "2024-01-01").json()
    assert d["config_version"] == 3 and d["probabilities"] == [1 / 3] * 3 and d["propensity"] == 1 / 3


@pytest.mark.parametrize(
    ("value", "raw"),
    [
        (0.34, None),  # above 1/K for K = 3
        (0.6, None),  # above 1/2, the bound for any K
        (-0.01, None),
        (None, "NaN"),
        (None, "Infinity"),
        ("0.05", None),
        (True, None),
        ([0.05], None),
    ],
    ids=["above-1/K", "above-1/2", "negative", "nan", "infinity", "string", "bool", "list"],
)
def test_invalid_min_propensity_is_422_and_writes_nothing(api: Api, db_url: str, value: Any, raw: str | None) -> None:
    body = json.dumps(experiment_body(name="floored", min_propensity=value if raw is None else 0.123))
    if raw is not None:
        body = body.replace("0.123", raw)
    r = api.c.post("/experiments", content=body, headers={**ADMIN, "Content-Type": "application/json"})
    problem = assert_problem(r, 422, "validation_error")
    assert any(e["loc"][-1] == "min_propensity" for e in problem["errors"]), problem
    assert "min_propensity" in problem["detail"]
    assert _count(db_url, "SELECT count(*) FROM experiments") == 0
    assert _count(db_url, "SELECT count(*) FROM experiment_versions") == 0

    exp = api.create_experiment(min_propensity=0.1)
    r = api.c.patch(f"/experiments/{exp['id']}", content=body.replace('"floored"', '"renamed"'),
                    headers={**ADMIN, "Content-Type": "application/json"})
    assert any(e["loc"][-1] == "min_propensity" for e in assert_problem(r, 422, "validation_error")["errors"])
    after = api.c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()
    assert after["version"] == 1 and after["min_propensity"] == 0.1 and after["name"] == exp["name"]


def test_appending_arms_beyond_the_floor_is_422(api: Api, db_url: str) -> None:
    """A floor valid for 3 arms but above 1/4: appending a fourth arm is refused, naming the floor."""
    exp = api.create_experiment(min_propensity=0.3)
    arms = [*exp["arms"], {"name": "D", "value": 0.1}]
    arms = [{"name": a["name"], "value": a["value"]} for a in arms]
    r = api.c.patch(f"/experiments/{exp['id']}", json={"arms": arms}, headers=ADMIN)
    problem = assert_problem(r, 422, "validation_error")
    assert problem["errors"][0]["loc"] == ["body", "min_propensity"] and "min_propensity" in problem["detail"]
    assert api.c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()["version"] == 1
    assert _count(db_url, "SELECT count(*) FROM experiment_versions") == 1
    r = api.c.patch(f"/experiments/{exp['id']}", json={"arms": arms, "min_propensity": 0.25}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["version"] == 2


@pytest.mark.slow
def test_load_experiments_reads_min_propensity(api: Api, db_url: str, tmp_path: Path) -> None:
    """``python -m app.cli load-experiments`` takes the floor from a YAML file; a bad one writes nothing."""
    spec = [experiment_body(name="floored", min_propensity=0.05), experiment_body(name="plain")]
    path = tmp_path / "experiments.yaml"
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}, "STRIDE_DATABASE_URL": db_url,
           "STRIDE_DATA_DIR": str(tmp_path / "data")}

    def load() -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "app.cli", "load-experiments", str(path)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=120, check=False)

    path.write_text(yaml.safe_dump({"experiments": spec}))
    assert load().returncode == 0
    items = {e["name"]: e for e in api.c.get("/experiments", headers=ADMIN).json()["items"]}
    assert items["floored"]["min_propensity"] == 0.05 and items["plain"]["min_propensity"] == 0.0
    spec[0]["min_propensity"] = 0.1
    path.write_text(yaml.safe_dump(spec))
    assert load().returncode == 0
    floored = api.c.get(f"/experiments/{items['floored']['id']}", headers=ADMIN).json()
    assert floored["version"] == 2 and floored["min_propensity"] == 0.1
    spec[1]["min_propensity"] = 0.5  # above 1/3: the whole file is refused
    path.write_text(yaml.safe_dump(spec))
    proc = load()
    assert proc.returncode != 0 and "min_propensity" in proc.stderr
    assert api.c.get(f"/experiments/{items['plain']['id']}", headers=ADMIN).json()["version"] == 1
    assert _count(db_url, "SELECT count(*) FROM experiment_versions") == 3


# Floats whose shortest repr is long, subnormal, or near 1: stored as JSON text, read back exactly.
HARD_FLOATS = (0.1 + 0.2, 1 / 3, 2 / 3 - 1e-17, 5e-324, 2.2250738585072014e-308, 1 - 2**-53, 0.05 + 0.9 / 7)


def test_probabilities_round_trip_exactly(db_url: str, tmp_path: Path) -> None:
    database = Database(db_url, make_settings(db_url, tmp_path))
    now = dt.datetime(2025, 1, 2, 3, 4, 5, tzinfo=dt.UTC)
    try:
        with database.transaction() as conn:
            conn.exec_driver_sql(
                "INSERT INTO experiments (name, current_version, created_at, updated_at) "
                "VALUES ('e', 1, '2025-01-01 00:00:00', '2025-01-01 00:00:00')"
            )
            eid = int(conn.exec_driver_sql("SELECT id FROM experiments").scalar_one())
            pid = repo.insert_player(conn, eid, "p", now)
            for day in (1, 2):
                row = repo.DecisionRow(
                    id=f"dec_{day}", player_id=pid, day=day, date=dt.date(2025, 1, day), arm_index=1,
                    propensity=HARD_FLOATS[1], forced=False, config_version=1, steps=None, created_at=now,
                    rewarded_at=None, probabilities=HARD_FLOATS if day == 1 else None,
                    reason="exploit" if day == 1 else None,
                )
                assert repo.insert_decision(conn, row)
        with database.transaction(write=False) as conn:
            first, second = repo.history_page(conn, pid, 0, 10)
            assert first.probabilities == HARD_FLOATS and first.reason == "exploit"
            assert all(type(x) is float for x in first.probabilities)
            assert second.probabilities is None and second.reason is None  # SQL NULL, not JSON null
            by_date = repo.decision_by_date(conn, pid, dt.date(2025, 1, 1))
            assert by_date is not None and by_date.probabilities == HARD_FLOATS
            assert conn.exec_driver_sql("SELECT count(*) FROM decisions WHERE probabilities IS NULL").scalar_one() == 1
            if conn.dialect.name == "postgresql":  # json keeps the text; jsonb would re-render numerics
                kind = conn.exec_driver_sql(
                    "SELECT data_type FROM information_schema.columns "
                    "WHERE table_name = 'decisions' AND column_name = 'probabilities'"
                ).scalar_one()
                assert kind == "json"
    finally:
        database.dispose()
