"""Voiding a player's latest decision (admin), on both databases."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.db import Database
from app.services import keys as keys_service
from tests.service.conftest import ADMIN, Api, assert_problem, make_settings

NOW = dt.datetime(2026, 5, 4, 9, 15, tzinfo=dt.UTC)


@pytest.fixture
def api(make_client: Callable[..., TestClient]) -> Api:
    return Api(make_client(clock=lambda: NOW))


def _void(api: Api, exp_id: int, player: str, decision_id: str, headers: dict[str, str] = ADMIN,
          **body: Any) -> Any:
    return api.c.post(
        f"/experiments/{exp_id}/players/{player}/decisions/{decision_id}/void", json=body or None, headers=headers
    )


def _history(api: Api, key: dict[str, str], player: str) -> list[dict[str, Any]]:
    return api.c.get(f"/players/{player}/history", headers=key).json()["items"]  # type: ignore[no-any-return]


def _rows(db_url: str, sql: str, **params: Any) -> list[dict[str, Any]]:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return [dict(r._mapping) for r in conn.execute(text(sql), params)]
    finally:
        engine.dispose()


def _walk(api: Api, key: dict[str, str], player: str, dates: list[str]) -> list[dict[str, Any]]:
    out = []
    for date in dates:
        r = api.next_arm(key, player, date)
        assert r.status_code == 201, r.text
        out.append(r.json())
    return out


def test_void_the_latest_decision_and_decide_the_day_again(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key()
    d1, d2 = _walk(api, key, "p", ["2024-05-01", "2024-05-02"])
    assert api.reward(key, "p", d2["decision_id"], 5000).status_code == 201
    (typo,) = _walk(api, key, "p", ["2042-05-03"])
    r = _void(api, exp_id, "p", typo["decision_id"], reason="2042 typed for 2024")
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["decision"] == typo
    assert out["voided_by"] == "STRIDE_ADMIN_KEY" and out["reason"] == "2042 typed for 2024"
    assert dt.datetime.fromisoformat(out["voided_at"]) == NOW

    # Gone from the log, the history and the summary; no reward can be attached to it.
    assert [d["decision_id"] for d in _history(api, key, "p")] == [d1["decision_id"], d2["decision_id"]]
    summary = api.c.get("/players/p", headers=key).json()
    assert summary["decisions"] == 2 and summary["latest_day"] == 2 and summary["latest_date"] == "2024-05-02"
    assert typo["decision_id"] not in str(summary)
    assert_problem(api.reward(key, "p", typo["decision_id"], 10), 404, "decision_not_found")

    # The next next-arm decides day 3 again, for the right date; same log and day: same arm.
    redo = api.next_arm(key, "p", "2024-05-03")
    assert redo.status_code == 201
    assert redo.json()["day"] == 3 and redo.json()["decision_id"] != typo["decision_id"]
    assert (redo.json()["arm"], redo.json()["propensity"]) == (typo["arm"], typo["propensity"])
    assert [d["day"] for d in _history(api, key, "p")] == [1, 2, 3]

    # The audit row: every column of the decision as it was, plus who, when and why.
    (audit,) = _rows(db_url, "SELECT * FROM voided_decisions")
    assert audit["id"] == typo["decision_id"] and audit["day"] == 3 and str(audit["date"]) == "2042-05-03"
    assert audit["arm_index"] == typo["arm"]["index"] and audit["propensity"] == typo["propensity"]
    assert bool(audit["forced"]) == typo["forced"] and audit["config_version"] == typo["config_version"]
    assert audit["steps"] is None and audit["rewarded_at"] is None
    assert audit["voided_by"] == "STRIDE_ADMIN_KEY" and audit["void_reason"] == "2042 typed for 2024"
    assert str(audit["voided_at"]).startswith("2026-05-04")
    assert len(_rows(db_url, "SELECT id FROM decisions")) == 3


def test_a_void_again_answers_the_same_record(api: Api) -> None:
    exp_id, key = api.experiment_with_key()
    (d,) = _walk(api, key, "p", ["2024-05-01"])
    first = _void(api, exp_id, "p", d["decision_id"])
    assert first.status_code == 200 and first.json()["reason"] is None
    again = _void(api, exp_id, "p", d["decision_id"], reason="a different reason")
    assert again.status_code == 200 and again.json() == first.json()
    assert _history(api, key, "p") == []
    # The player starts over at day 1 (a player without decisions is still known).
    assert api.next_arm(key, "p", "2024-05-02").json()["day"] == 1


def test_a_stored_admin_key_is_recorded_by_its_id(api: Api, db_url: str, tmp_path: Path) -> None:
    exp_id, key = api.experiment_with_key()
    (d,) = _walk(api, key, "p", ["2024-05-01"])
    database = Database(db_url, make_settings(db_url, tmp_path))
    try:
        with database.transaction() as session:
            admin = keys_service.create_key(session, "admin", None, "ops", NOW)
    finally:
        database.dispose()
    r = _void(api, exp_id, "p", d["decision_id"], headers={"Authorization": f"Bearer {admin.key}"})
    assert r.status_code == 200, r.text
    assert r.json()["voided_by"] == admin.id
    assert _rows(db_url, "SELECT voided_by FROM voided_decisions") == [{"voided_by": admin.id}]


def test_void_refusals_change_nothing(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key()
    other_exp, other_key = api.experiment_with_key()
    d1, d2 = _walk(api, key, "p", ["2024-05-01", "2024-05-02"])
    (q1,) = _walk(api, key, "q", ["2024-05-01"])
    (o1,) = _walk(api, other_key, "p", ["2024-05-01"])
    assert api.reward(key, "p", d2["decision_id"], 4200).status_code == 201
    before = _history(api, key, "p")

    body = assert_problem(_void(api, exp_id, "p", d2["decision_id"]), 409, "decision_rewarded")
    assert body["stored_steps"] == 4200
    body = assert_problem(_void(api, exp_id, "p", d1["decision_id"]), 409, "decision_not_latest")
    assert (body["day"], body["latest_day"]) == (1, 2)
    assert_problem(_void(api, exp_id, "p", "dec_nope"), 404, "decision_not_found")
    assert_problem(_void(api, exp_id, "p", q1["decision_id"]), 404, "decision_not_found")  # another player's
    assert_problem(_void(api, exp_id, "p", o1["decision_id"]), 404, "decision_not_found")  # another experiment's
    assert_problem(_void(api, other_exp, "q", q1["decision_id"]), 404, "player_not_found")
    assert_problem(_void(api, 10**6, "p", d2["decision_id"]), 404, "experiment_not_found")
    assert_problem(_void(api, exp_id, "q", q1["decision_id"], headers=key), 403, "role_forbidden")
    assert_problem(_void(api, exp_id, "q", q1["decision_id"], headers={}), 401, "unauthorized")
    assert_problem(_void(api, exp_id, "q", q1["decision_id"], reason="x" * 2001), 422, "validation_error")
    assert_problem(_void(api, exp_id, "bad id!", q1["decision_id"]), 422, "validation_error")
    assert_problem(_void(api, exp_id, "p", "dec%00x"), 422, "validation_error")  # NUL: PostgreSQL cannot compare it
    assert_problem(api.reward(key, "p", "dec\u0000x", 1), 422, "validation_error")

    assert _history(api, key, "p") == before
    assert [d["decision_id"] for d in _history(api, key, "q")] == [q1["decision_id"]]
    assert _rows(db_url, "SELECT id FROM voided_decisions") == []


def test_erasing_a_player_erases_their_voided_decisions(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key()
    (d,) = _walk(api, key, "p", ["2024-05-01"])
    assert _void(api, exp_id, "p", d["decision_id"]).status_code == 200
    assert api.c.delete("/players/p", headers=key).status_code == 204
    assert _rows(db_url, "SELECT id FROM voided_decisions") == []


def test_void_lets_a_player_locked_out_by_a_far_date_continue(
    make_client: Callable[..., TestClient],
) -> None:
    """A far-future date decided before the window existed (here: on a virtual calendar), then the
    real calendar: every real date is "before the latest"; voiding that decision lets the player on."""
    api = Api(make_client(clock=lambda: NOW))
    exp_id, key = api.experiment_with_key(calendar="virtual")
    _, far = _walk(api, key, "p", ["2026-05-03", "9999-12-31"])
    api.c.patch(f"/experiments/{exp_id}", json={"calendar": "real"}, headers=ADMIN)
    assert_problem(api.next_arm(key, "p", "2026-05-04"), 409, "date_before_latest")
    assert _void(api, exp_id, "p", far["decision_id"], reason="device clock").status_code == 200
    today = api.next_arm(key, "p", "2026-05-04").json()
    assert today["day"] == 2 and today["date"] == "2026-05-04"


def test_the_openapi_document_describes_voiding(api: Api) -> None:
    doc = api.c.get("/openapi.json").json()
    op = doc["paths"]["/experiments/{experiment_id}/players/{player_id}/decisions/{decision_id}/void"]["post"]
    assert {"200", "401", "403", "404", "409", "422"} <= set(op["responses"])
    assert "decision_rewarded" in op["responses"]["409"]["description"]
    assert "decision_not_latest" in op["description"] and op["security"]


def test_a_decision_is_inserted_only_on_the_log_it_was_computed_from(db_url: str, tmp_path: Path) -> None:
    """The insert's guard against a concurrent void: day t lands only if the decision the log
    ended with is still day t - 1."""
    from app.repositories import players as repo
    from app.repositories.players import DecisionRow

    def row(pid: int, day: int) -> DecisionRow:
        return DecisionRow(f"dec_{day}_{pid}", pid, day, dt.date(2024, 1, day), 0, 0.5, False, 1, None, NOW, None)

    database = Database(db_url, make_settings(db_url, tmp_path))
    try:
        with database.transaction() as conn:
            conn.exec_driver_sql(
                "INSERT INTO experiments (name, current_version, created_at, updated_at) "
                "VALUES ('e', 1, '2025-01-01 00:00:00+00', '2025-01-01 00:00:00+00')"
            )
            eid = int(conn.exec_driver_sql("SELECT id FROM experiments").scalar_one())
            pid = repo.insert_player(conn, eid, "p", NOW)
            assert repo.insert_decision(conn, row(pid, 1), None)
            assert not repo.insert_decision(conn, row(pid, 2), "dec_voided")  # not the log's last decision
            assert not repo.insert_decision(conn, row(pid, 3), f"dec_1_{pid}")  # not day t - 1
            assert repo.insert_decision(conn, row(pid, 2), f"dec_1_{pid}")
            conn.exec_driver_sql(f"DELETE FROM decisions WHERE id = 'dec_2_{pid}'")  # a void
            assert not repo.insert_decision(conn, row(pid, 3), f"dec_2_{pid}")
            assert repo.log(conn, pid).ids == (f"dec_1_{pid}",)
    finally:
        database.dispose()
