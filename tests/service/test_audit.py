"""The audit log on both databases: one row per successful write made with a key (who, which
role, what, the versions or object), none for a failed request, none for the players' own calls;
written in the write's transaction (a write whose row cannot be written is not made); paged by
GET /experiments/{id}/audit and exported. Key expiry: 401 expired_key, also from the cache."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
from typing import Any

from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.services import keys as keys_service
from tests.service.conftest import ADMIN, PAPER_ARMS, Api, assert_problem, experiment_body
from tests.service.test_roles import make_key

T0 = dt.datetime(2024, 3, 1, 12, tzinfo=dt.UTC)


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _audit(api: Api, exp_id: int, **params: Any) -> dict[str, Any]:
    r = api.c.get(f"/experiments/{exp_id}/audit", params=params, headers=ADMIN)
    assert r.status_code == 200, r.text
    return r.json()  # type: ignore[no-any-return]


def _db_rows(db_url: str, exp_id: int) -> list[tuple[Any, ...]]:
    engine = create_engine(db_url)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT key_id, role, action, object_id, version_before, version_after, changed "
                                 "FROM audit_log WHERE experiment_id = :e ORDER BY id"), {"e": exp_id}).all()
    engine.dispose()
    return [(*r[:6], bool(r[6])) for r in rows]


def test_every_write_appends_its_row_and_failures_none(api: Api, db_url: str) -> None:
    exp = api.create_experiment(name="audited", pooling={"kind": "empirical_bayes"},
                                strategy={"kind": "thompson"}, oracle={"kind": "mean"})
    exp_id = exp["id"]
    manager = make_key(api, exp_id, "manager")
    mkey = _bearer(manager["key"])
    client = make_key(api, exp_id, "client", headers=mkey)
    ckey = _bearer(client["key"])
    # the players' own calls write no audit row
    d = api.next_arm(ckey, "p1", "2024-03-01").json()
    api.next_arm(ckey, "p2", "2024-03-01")
    assert api.reward(ckey, "p2", api.next_arm(ckey, "p2", "2024-03-01").json()["decision_id"], 900).status_code == 201
    assert api.c.get("/players/p1", headers=ckey).status_code == 200
    # writes by the manager
    assert api.c.patch(f"/experiments/{exp_id}", json={"forced_pulls": 2}, headers=mkey).json()["version"] == 2
    assert api.c.patch(f"/experiments/{exp_id}", json={"forced_pulls": 2}, headers=mkey).status_code == 200  # no-op
    r = api.c.post(f"/experiments/{exp_id}/players/p1/decisions/{d['decision_id']}/void",
                   json={"reason": "wrong date"}, headers=mkey)
    assert r.status_code == 200
    assert r.json()["voided_by"] == manager["id"]
    snap = api.c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2024-03-01T12:00:00Z"}, headers=mkey)
    assert snap.status_code == 201, snap.text
    again = api.c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2024-03-01T12:00:00Z"}, headers=mkey)
    assert again.status_code == 200
    assert api.c.delete(f"/experiments/{exp_id}/keys/{client['id']}", headers=mkey).status_code == 204
    assert api.c.delete(f"/experiments/{exp_id}/keys/{client['id']}", headers=ADMIN).status_code == 204  # again

    # failures: nothing written, no row
    rows_before = _db_rows(db_url, exp_id)
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json={"arms": PAPER_ARMS[:2]}, headers=mkey), 422,
                   "arms_removed")
    assert_problem(api.c.post(f"/experiments/{exp_id}/keys", json={"role": "manager"}, headers=mkey), 403,
                   "role_forbidden")
    assert_problem(api.c.post(f"/experiments/{exp_id}/keys", json={"expires_at": "2000-01-01T00:00:00Z"},
                              headers=ADMIN), 422, "expires_in_past")
    assert_problem(api.c.delete(f"/experiments/{exp_id}/keys/key_nope", headers=ADMIN), 404, "key_not_found")
    assert_problem(api.c.post(f"/experiments/{exp_id}/players/p1/decisions/dec_nope/void", headers=ADMIN), 404,
                   "decision_not_found")
    assert_problem(api.c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2999-01-01T00:00:00Z"},
                              headers=ADMIN), 422, "cutoff_in_future")
    assert_problem(api.c.post("/experiments", json=experiment_body(name="audited"), headers=ADMIN), 409,
                   "experiment_exists")
    assert _db_rows(db_url, exp_id) == rows_before

    mid, sid = manager["id"], str(snap.json()["id"])
    assert rows_before == [
        ("STRIDE_ADMIN_KEY", "admin", "experiment.create", str(exp_id), None, 1, True),
        ("STRIDE_ADMIN_KEY", "admin", "key.create", mid, None, None, True),
        (mid, "manager", "key.create", client["id"], None, None, True),
        (mid, "manager", "experiment.update", str(exp_id), 1, 2, True),
        (mid, "manager", "experiment.update", str(exp_id), 2, 2, False),
        (mid, "manager", "decision.void", d["decision_id"], None, None, True),
        (mid, "manager", "prior.refresh", sid, 2, 2, True),
        (mid, "manager", "prior.refresh", sid, 2, 2, False),
        (mid, "manager", "key.revoke", client["id"], None, None, True),
        ("STRIDE_ADMIN_KEY", "admin", "key.revoke", client["id"], None, None, False),
    ]
    page = _audit(api, exp_id)
    assert page["total"] == 10 and page["next_after_id"] is None
    items = page["items"]
    assert items[1]["detail"] == {"role": "manager", "label": None, "expires_at": None}
    assert items[3]["detail"] == {"fields": ["forced_pulls"], "metadata": []}
    assert items[5]["detail"] == {"player_id": "p1", "reason": "wrong date"}
    assert items[6]["detail"]["period"] == "manual:2024-03-01T12:00:00.000000Z"
    assert [i["id"] for i in items] == sorted(i["id"] for i in items)


def test_the_audit_log_pages_and_is_readable_by_manager_and_analyst(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    for i in range(4):
        assert api.c.patch(f"/experiments/{exp_id}", json={"description": f"d{i}"}, headers=ADMIN).status_code == 200
    seen: list[int] = []
    after = 0
    while True:
        page = _audit(api, exp_id, limit=2, after_id=after)
        assert page["total"] == 5
        seen += [i["id"] for i in page["items"]]
        if page["next_after_id"] is None:
            break
        after = page["next_after_id"]
    assert len(seen) == 5 == len(set(seen))
    for role in ("manager", "analyst"):
        key = _bearer(make_key(api, exp_id, role)["key"])
        body = api.c.get(f"/experiments/{exp_id}/audit", headers=key).json()
        assert body["total"] == 5 + (1 if role == "manager" else 2)  # the keys made meanwhile
    assert_problem(api.c.get("/experiments/999999/audit", headers=ADMIN), 404, "experiment_not_found")


def test_the_export_includes_the_audit_log(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    api.c.patch(f"/experiments/{exp_id}", json={"seed": 5}, headers=ADMIN)
    key = _bearer(make_key(api, exp_id, "analyst")["key"])
    page = api.c.get(f"/experiments/{exp_id}/audit", headers=key).json()["items"]
    r = api.c.get(f"/experiments/{exp_id}/export", params={"records": "audit", "format": "jsonl"}, headers=key)
    assert r.status_code == 200 and 'audit.jsonl"' in r.headers["content-disposition"]
    lines = [json.loads(x) for x in r.text.splitlines()]
    assert lines == [{k: v for k, v in item.items()} for item in page]
    r = api.c.get(f"/experiments/{exp_id}/export", params={"records": "audit"}, headers=key)
    assert r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [row["action"] for row in rows] == ["experiment.create", "experiment.update", "key.create"]
    assert rows[1]["version_before"] == "1" and rows[1]["version_after"] == "2" and rows[1]["changed"] == "True"
    assert json.loads(rows[2]["detail"])["role"] == "analyst"


def test_a_write_whose_audit_row_fails_is_not_made(api: Api, db_url: str) -> None:
    """Same transaction: with the audit table gone, the write fails (500) and leaves nothing."""
    exp_id = api.create_experiment(name="kept")["id"]
    engine = create_engine(db_url)
    with engine.begin() as conn:
        conn.execute(text("ALTER TABLE audit_log RENAME TO audit_log_away"))
    try:
        # (a missing table is an OperationalError on SQLite, which the service answers 503)
        for r in (api.c.post("/experiments", json=experiment_body(name="lost"), headers=ADMIN),
                  api.c.patch(f"/experiments/{exp_id}", json={"seed": 9}, headers=ADMIN),
                  api.c.post(f"/experiments/{exp_id}/keys", headers=ADMIN)):
            assert r.status_code in (500, 503) and r.json()["code"] in ("internal_error", "database_unavailable")
    finally:
        with engine.begin() as conn:
            conn.execute(text("ALTER TABLE audit_log_away RENAME TO audit_log"))
        engine.dispose()
    names = [e["name"] for e in api.c.get("/experiments", headers=ADMIN).json()["items"]]
    assert names == ["kept"]
    assert api.c.get(f"/experiments/{exp_id}", headers=ADMIN).json()["version"] == 1
    assert api.c.get(f"/experiments/{exp_id}/keys", headers=ADMIN).json() == []
    assert _audit(api, exp_id)["total"] == 1


class Clock:
    def __init__(self, now: dt.datetime) -> None:
        self.now = now

    def __call__(self) -> dt.datetime:
        return self.now


def test_an_expired_key_answers_401_expired_key(make_client: Any) -> None:
    clock = Clock(T0)
    api = Api(make_client(clock=clock, auth_cache_seconds=60))
    exp_id = api.create_experiment()["id"]
    until = T0 + dt.timedelta(hours=1)
    made = {role: make_key(api, exp_id, role, expires_at=until.isoformat()) for role in ("analyst", "client")}
    assert made["analyst"]["expires_at"] == until.isoformat().replace("+00:00", "Z")
    analyst, client = _bearer(made["analyst"]["key"]), _bearer(made["client"]["key"])
    assert api.c.get(f"/experiments/{exp_id}", headers=analyst).status_code == 200  # cached now
    assert api.next_arm(client, "p1", "2024-03-01").status_code == 201
    clock.now = until
    assert_problem(api.c.get(f"/experiments/{exp_id}", headers=analyst), 401, "expired_key")  # from the cache
    assert_problem(api.next_arm(client, "p1", "2024-03-02"), 401, "expired_key")
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json={"seed": "bad"}, headers=analyst), 401, "expired_key")
    listed = {k["id"]: k for k in api.c.get(f"/experiments/{exp_id}/keys", headers=ADMIN).json()}
    assert listed[made["client"]["id"]]["expires_at"] is not None and not listed[made["client"]["id"]]["revoked"]


def test_an_expired_key_is_refused_without_the_cache(make_client: Any) -> None:
    clock = Clock(T0)
    c: TestClient = make_client(clock=clock, auth_cache_seconds=0)
    api = Api(c)
    exp_id = api.create_experiment()["id"]
    state = c.app.state  # type: ignore[attr-defined]
    with state.db.transaction() as session:  # a global analyst key, as the command line makes it
        made = keys_service.create_key(session, "analyst", None, None, T0, expires_at=T0 + dt.timedelta(seconds=1))
    assert c.get(f"/experiments/{exp_id}/report", headers=_bearer(made.key)).status_code == 200
    clock.now = T0 + dt.timedelta(seconds=2)
    assert_problem(c.get(f"/experiments/{exp_id}/report", headers=_bearer(made.key)), 401, "expired_key")
