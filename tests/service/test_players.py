"""Decisions, rewards and players through the API (client side), on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from tests.service.conftest import ADMIN, Api, assert_problem


def _count(db_url: str, sql: str) -> int:
    engine = create_engine(db_url)
    with engine.connect() as conn:
        n = int(conn.execute(text(sql)).scalar_one())
    engine.dispose()
    return n


def test_next_arm_shape_and_idempotency(api: Api) -> None:
    _, key = api.experiment_with_key()
    r = api.next_arm(key, "17", "2024-05-01")
    assert r.status_code == 201, r.text
    d = r.json()
    assert set(d) >= {"decision_id", "arm", "day", "propensity", "config_version"}
    assert d["day"] == 1 and d["date"] == "2024-05-01" and d["config_version"] == 1
    assert d["arm"]["name"] == ["A", "B", "C"][d["arm"]["index"]]
    assert 0 < d["propensity"] <= 1 and d["forced"] is True and d["steps"] is None
    again = api.next_arm(key, "17", "2024-05-01")
    assert again.status_code == 200 and again.json() == d
    nxt = api.next_arm(key, "17", "2024-05-03")  # calendar gaps do not matter: t counts decisions
    assert nxt.status_code == 201 and nxt.json()["day"] == 2


def test_next_arm_defaults_to_today_utc(api: Api) -> None:
    _, key = api.experiment_with_key()
    before = dt.datetime.now(dt.UTC).date()
    for body in (None, {}):
        r = api.c.post("/players/p1/next-arm", json=body, headers=key)
        assert r.status_code in (200, 201), r.text
        assert r.json()["date"] in {before.isoformat(), dt.datetime.now(dt.UTC).date().isoformat()}
    r = api.c.post("/players/p2/next-arm", headers=key)  # no body at all
    assert r.status_code == 201


def test_date_before_latest_is_refused(api: Api) -> None:
    _, key = api.experiment_with_key()
    assert api.next_arm(key, "p", "2024-05-10").status_code == 201
    body = assert_problem(api.next_arm(key, "p", "2024-05-09"), 409, "date_before_latest")
    assert body["latest_date"] == "2024-05-10" and "2024-05-09" in body["detail"]
    assert api.next_arm(key, "p", "2024-05-10").status_code == 200  # the existing one is still served


def test_an_earlier_decided_date_is_served_and_an_undecided_one_refused(api: Api) -> None:
    """Replays of any earlier date return its decision; a date between decided ones is refused."""
    _, key = api.experiment_with_key()
    made = {date: api.next_arm(key, "p", date).json() for date in ("2024-05-01", "2024-05-03", "2024-05-10")}
    assert [d["day"] for d in made.values()] == [1, 2, 3]
    for date in ("2024-05-03", "2024-05-01", "2024-05-10"):
        r = api.next_arm(key, "p", date)
        assert r.status_code == 200 and r.json() == made[date], date
    for date in ("2024-05-02", "2024-04-30", "2024-05-09"):
        body = assert_problem(api.next_arm(key, "p", date), 409, "date_before_latest")
        assert body["latest_date"] == "2024-05-10" and body["latest_day"] == 3
    assert api.next_arm(key, "p", "2024-05-11").json()["day"] == 4


@pytest.mark.parametrize(
    "body",
    [
        {"date": "2024-13-01"},
        {"date": "2024-02-30"},
        {"date": "24-01-01"},
        {"date": "2024-01-01T00:00:00"},
        {"date": 20240101},
        {"date": 1.5},
        {"date": None, "extra": 1},
        {"dat": "2024-01-01"},
        [],
        "2024-01-01",
    ],
)
def test_next_arm_invalid_body_is_422(api: Api, db_url: str, body: Any) -> None:
    _, key = api.experiment_with_key()
    r = api.c.post("/players/p/next-arm", json=body, headers=key)
    assert_problem(r, 422, "validation_error")
    assert _count(db_url, "SELECT count(*) FROM decisions") == 0


@pytest.mark.parametrize("player", ["-starts-with-dash", "x" * 129, "has space", "sl%2Fash", "ü"])
def test_invalid_player_id_is_422(api: Api, player: str) -> None:
    _, key = api.experiment_with_key()
    r = api.c.post(f"/players/{player}/next-arm", json={"date": "2024-01-01"}, headers=key)
    assert r.status_code in (404, 422), r.text
    assert r.headers["content-type"].startswith("application/problem+json")


def test_malformed_json_is_422(api: Api) -> None:
    _, key = api.experiment_with_key()
    r = api.c.post("/players/p/next-arm", content=b'{"date": ', headers={**key, "Content-Type": "application/json"})
    assert_problem(r, 422, "malformed_json")


def test_body_too_large_is_413(make_client: Any) -> None:
    c = make_client(max_body_bytes=1024)
    api = Api(c)
    _, key = api.experiment_with_key()
    r = c.post("/players/p/next-arm", content=b'{"date": "' + b"x" * 2000 + b'"}',
               headers={**key, "Content-Type": "application/json"})
    assert_problem(r, 413, "payload_too_large")


# --- rewards --------------------------------------------------------------------------------------


def test_reward_lifecycle(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key()
    d = api.next_arm(key, "p", "2024-05-01").json()
    r = api.reward(key, "p", d["decision_id"], 4321)
    assert r.status_code == 201 and r.json()["status"] == "stored" and r.json()["steps"] == 4321
    r = api.reward(key, "p", d["decision_id"], 4321)
    assert r.status_code == 200 and r.json()["status"] == "unchanged"
    body = assert_problem(api.reward(key, "p", d["decision_id"], 4322), 409, "reward_conflict")
    assert body["stored_steps"] == 4321
    r = api.reward(key, "p", d["decision_id"], 4322, replace=True)
    assert r.status_code == 200 and r.json()["status"] == "replaced"
    assert api.next_arm(key, "p", "2024-05-01").json()["steps"] == 4322
    r = api.reward(key, "p", d["decision_id"], 4322, replace=True)
    assert r.status_code == 200 and r.json()["status"] == "unchanged"
    assert _count(db_url, "SELECT count(*) FROM decisions WHERE steps = 4322") == 1


def test_reward_zero_and_cap(make_client: Any) -> None:
    api = Api(make_client(max_steps=50_000))
    _, key = api.experiment_with_key()
    d1 = api.next_arm(key, "p", "2024-05-01").json()
    assert api.reward(key, "p", d1["decision_id"], 0).status_code == 201
    d2 = api.next_arm(key, "p", "2024-05-02").json()
    assert api.reward(key, "p", d2["decision_id"], 50_000).status_code == 201
    d3 = api.next_arm(key, "p", "2024-05-03").json()
    body = assert_problem(api.reward(key, "p", d3["decision_id"], 50_001), 422, "validation_error")
    assert body["errors"][0]["loc"] == ["body", "steps"]
    assert api.next_arm(key, "p", "2024-05-03").json()["steps"] is None


@pytest.mark.parametrize(
    "raw",
    [
        '{"decision_id": "%s", "steps": NaN}',
        '{"decision_id": "%s", "steps": Infinity}',
        '{"decision_id": "%s", "steps": -Infinity}',
        '{"decision_id": "%s", "steps": 1e309}',
        '{"decision_id": "%s", "steps": -1}',
        '{"decision_id": "%s", "steps": "100"}',
        '{"decision_id": "%s", "steps": 100.5}',
        '{"decision_id": "%s", "steps": 100.0}',
        '{"decision_id": "%s", "steps": true}',
        '{"decision_id": "%s", "steps": null}',
        '{"decision_id": "%s", "steps": [100]}',
        '{"decision_id": "%s", "steps": 10000000000000000000000000}',
        '{"decision_id": "%s"}',
        '{"steps": 100, "_": "%s"}',
        '{"decision_id": "%s", "steps": 100, "note": "x"}',
        '{"decision_id": "%s", "steps": 100, "replace": "yes"}',
        '{"decision_id": 5, "steps": 100, "_": "%s"}',
        '["%s"]',
    ],
)
def test_invalid_reward_is_422_and_writes_nothing(api: Api, db_url: str, raw: str) -> None:
    _, key = api.experiment_with_key()
    d = api.next_arm(key, "p", "2024-05-01").json()
    r = api.c.post(
        "/players/p/rewards", content=(raw % d["decision_id"]).encode(),
        headers={**key, "Content-Type": "application/json"},
    )
    body = assert_problem(r, 422, "validation_error")
    assert body["errors"], body
    text_ = r.text.lower()
    assert "nan" not in text_ and "infinity" not in text_.replace("finite", ""), r.text
    assert _count(db_url, "SELECT count(*) FROM decisions WHERE steps IS NOT NULL") == 0


def test_unknown_decision_is_404(api: Api) -> None:
    _, key = api.experiment_with_key()
    api.next_arm(key, "p", "2024-05-01")
    assert_problem(api.reward(key, "p", "dec_" + "0" * 32, 10), 404, "decision_not_found")
    assert_problem(api.reward(key, "nobody", "dec_" + "0" * 32, 10), 404, "decision_not_found")


def test_decision_of_another_player_is_404(api: Api) -> None:
    _, key = api.experiment_with_key()
    d = api.next_arm(key, "alice", "2024-05-01").json()
    api.next_arm(key, "bob", "2024-05-01")
    assert_problem(api.reward(key, "bob", d["decision_id"], 10), 404, "decision_not_found")


def test_late_and_out_of_order_rewards(api: Api) -> None:
    _, key = api.experiment_with_key()
    ids = [api.next_arm(key, "p", f"2024-05-0{i}").json()["decision_id"] for i in range(1, 5)]
    for i in (2, 0, 3):  # out of order, one (index 1) never arrives
        assert api.reward(key, "p", ids[i], 1000 * (i + 1)).status_code == 201
    hist = api.c.get("/players/p/history", headers=key).json()["items"]
    assert [h["steps"] for h in hist] == [1000, None, 3000, 4000]


# --- scoping --------------------------------------------------------------------------------------


def test_scoping_between_two_experiments(api: Api) -> None:
    exp_a, key_a = api.experiment_with_key(name="a")
    exp_b, key_b = api.experiment_with_key(name="b", strategy={"kind": "ucbt"}, oracle={"kind": "mean"})
    da = api.next_arm(key_a, "shared-id", "2024-05-01").json()
    # the same external id in experiment b is a different player with its own log
    db = api.next_arm(key_b, "shared-id", "2024-05-01").json()
    assert db["decision_id"] != da["decision_id"] and db["day"] == 1
    # a's decision does not exist for b
    assert_problem(api.reward(key_b, "shared-id", da["decision_id"], 10), 404, "decision_not_found")
    assert api.reward(key_a, "shared-id", da["decision_id"], 10).status_code == 201
    # a player only in a is unknown to b
    api.next_arm(key_a, "only-a", "2024-05-01")
    assert_problem(api.c.get("/players/only-a", headers=key_b), 404, "player_not_found")
    assert_problem(api.c.get("/players/only-a/history", headers=key_b), 404, "player_not_found")
    assert_problem(api.c.delete("/players/only-a", headers=key_b), 404, "player_not_found")
    assert api.c.get("/players/only-a", headers=key_a).status_code == 200
    # b's summary does not see a's reward
    assert api.c.get("/players/shared-id", headers=key_b).json()["rewarded"] == 0
    assert api.c.get("/players/shared-id", headers=key_a).json()["rewarded"] == 1
    assert exp_a != exp_b


# --- players --------------------------------------------------------------------------------------


def test_player_summary_history_and_delete(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key()
    start = dt.date(2024, 1, 1)
    decisions = []
    for i in range(25):
        d = api.next_arm(key, "p", (start + dt.timedelta(days=i)).isoformat()).json()
        decisions.append(d)
        if i % 3:
            api.reward(key, "p", d["decision_id"], 1000 + i)
    s = api.c.get("/players/p", headers=key).json()
    assert s["decisions"] == 25 and s["rewarded"] == 16 and s["latest_day"] == 25
    assert s["latest_date"] == "2024-01-25"
    assert sum(a["pulls"] for a in s["arms"]) == 25 and [a["name"] for a in s["arms"]] == ["A", "B", "C"]
    assert [d["day"] for d in s["recent"]] == list(range(25, 11, -1))  # 14 newest first

    seen: list[dict[str, Any]] = []
    after = 0
    while True:
        page = api.c.get(f"/players/p/history?after_day={after}&limit=10", headers=key).json()
        seen += page["items"]
        if page["next_after_day"] is None:
            break
        after = page["next_after_day"]
    assert [d["day"] for d in seen] == list(range(1, 26))
    assert [d["decision_id"] for d in seen] == [d["decision_id"] for d in decisions]
    assert_problem(api.c.get("/players/p/history?limit=0", headers=key), 422, "validation_error")
    assert_problem(api.c.get("/players/p/history?limit=501", headers=key), 422, "validation_error")
    assert_problem(api.c.get("/players/p/history?after_day=-1", headers=key), 422, "validation_error")

    assert api.c.delete("/players/p", headers=key).status_code == 204
    assert_problem(api.c.get("/players/p", headers=key), 404, "player_not_found")
    assert_problem(api.c.delete("/players/p", headers=key), 404, "player_not_found")
    assert _count(db_url, "SELECT count(*) FROM decisions") == 0
    assert _count(db_url, "SELECT count(*) FROM players") == 0
    # a returning player starts over
    assert api.next_arm(key, "p", "2024-01-01").json()["day"] == 1


def test_unknown_player_is_404(api: Api) -> None:
    _, key = api.experiment_with_key()
    assert_problem(api.c.get("/players/ghost", headers=key), 404, "player_not_found")
    assert_problem(api.c.get("/players/ghost/history", headers=key), 404, "player_not_found")


def test_errors_never_leak_internals(api: Api, monkeypatch: pytest.MonkeyPatch) -> None:
    from app.services import players as service

    _, key = api.experiment_with_key()

    def boom(*_: Any, **__: Any) -> None:
        raise RuntimeError("secret internal detail")

    monkeypatch.setattr(service, "compute_decision", boom)
    quiet = TestClient(api.c.app, raise_server_exceptions=False)  # shares the started app's state
    r = quiet.post("/players/p/next-arm", json={"date": "2024-01-01"}, headers=key)
    body = assert_problem(r, 500, "internal_error")
    assert "secret" not in r.text and "Traceback" not in r.text
    assert json.dumps(body)
    monkeypatch.undo()
    assert api.next_arm(key, "p", "2024-01-01").status_code == 201  # the failed one was rolled back


def test_admin_endpoints_see_no_player_routes_without_client_key(api: Api) -> None:
    assert_problem(api.c.get("/players/p", headers=ADMIN), 403, "role_forbidden")


@pytest.mark.postgres
def test_postgres_event_loop_and_thread_paths_decide_and_store_alike(pg_url: str, tmp_path: Any) -> None:
    """STRIDE_DB_ASYNC on (the default: the asyncio driver) and off (a worker thread) run the same
    service code: the same decisions, the same stored history, the same errors."""
    from app.main import create_app
    from tests.service.conftest import make_settings

    seen = {}
    for db_async in (True, False):
        app = create_app(make_settings(pg_url, tmp_path, db_async=db_async))
        with TestClient(app) as c:
            assert (app.state.db.async_engine is not None) is db_async
            api = Api(c)
            _, key = api.experiment_with_key(name=f"paths-{db_async}")  # same config and seed
            decisions = []
            for day in range(12):
                date = (dt.date(2024, 1, 1) + dt.timedelta(days=day)).isoformat()
                r = api.next_arm(key, "walker", date)
                assert r.status_code == 201, r.text
                d = r.json()
                again = api.next_arm(key, "walker", date)
                assert again.status_code == 200 and again.json()["decision_id"] == d["decision_id"]
                if day % 4 != 3:  # every fourth day without a reward
                    steps = 4000 + 700 * d["arm"]["index"] + 13 * day
                    assert api.reward(key, "walker", d["decision_id"], steps).status_code == 201
                decisions.append((d["day"], d["arm"]["index"], d["propensity"], d["forced"]))
            first = c.get("/players/walker/history", headers=key).json()["items"][0]
            conflict = api.reward(key, "walker", first["decision_id"], first["steps"] + 1)
            assert_problem(conflict, 409, "reward_conflict")
            before = api.next_arm(key, "walker", "2023-12-31")
            assert_problem(before, 409, "date_before_latest")
            items = c.get("/players/walker/history", headers=key).json()["items"]
            seen[db_async] = (decisions, [(i["day"], i["arm"]["index"], i["steps"]) for i in items])
    assert seen[True] == seen[False]
    assert len(seen[True][1]) == 12 and sum(s is None for _, _, s in seen[True][1]) == 3
