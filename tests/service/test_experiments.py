"""Experiments, versions and keys through the API (admin side), on SQLite and PostgreSQL."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.service.conftest import ADMIN, PAPER_ARMS, Api, assert_problem, experiment_body


def test_create_read_list(api: Api) -> None:
    created = api.create_experiment(name="walk", description="d")
    assert created["version"] == 1 and isinstance(created["id"], int)
    assert [a["name"] for a in created["arms"]] == ["A", "B", "C"]
    assert created["oracle"]["kind"] == "regression" and created["oracle"]["lags"] == 7
    got = api.c.get(f"/experiments/{created['id']}", headers=ADMIN)
    assert got.status_code == 200 and got.json() == created
    other = api.create_experiment(name="run", strategy={"kind": "ucbt"}, oracle={"kind": "mean"})
    listing = api.c.get("/experiments", headers=ADMIN).json()
    assert listing["total"] == 2 and [e["id"] for e in listing["items"]] == [created["id"], other["id"]]
    page = api.c.get("/experiments?limit=1&offset=1", headers=ADMIN).json()
    assert [e["id"] for e in page["items"]] == [other["id"]]


def test_defaults_and_all_strategies(api: Api) -> None:
    for strategy in (
        {"kind": "egreedy", "epsilon": 0.11},
        {"kind": "edecr", "epsilon": 0.7},
        {"kind": "ucb1", "c": 2500},
        {"kind": "ucbt"},
    ):
        body = {"name": f"s-{strategy['kind']}", "arms": PAPER_ARMS, "strategy": strategy}
        r = api.c.post("/experiments", json=body, headers=ADMIN)
        assert r.status_code == 201, r.text
        out = r.json()
        assert out["oracle"] == {"kind": "mean"} and out["forced_pulls"] == 1 and out["seed"] == 0
        assert out["strategy"]["kind"] == strategy["kind"]


def test_duplicate_name_is_409(api: Api) -> None:
    api.create_experiment(name="same")
    r = api.c.post("/experiments", json=experiment_body(name="same"), headers=ADMIN)
    assert_problem(r, 409, "experiment_exists")


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"strategy": {"kind": "egreedy", "epsilon": 1.5}}, "epsilon"),
        ({"strategy": {"kind": "softmax"}}, "strategy"),  # an unknown kind
        ({"strategy": {"kind": "thompson", "scale": 0}}, "scale"),
        ({"strategy": {"kind": "egreedy", "epsilon": 0.1, "typo": 1}}, "typo"),
        ({"oracle": {"kind": "regression", "lags": -1}}, "lags"),
        ({"oracle": {"kind": "regression", "lags": 7, "padding": "nope"}}, "padding"),
        ({"arms": [{"name": "A", "value": 0.0}]}, "arms"),
        ({"arms": [{"name": "A", "value": 0.0}, {"name": "A", "value": 1.0}]}, "unique"),
        ({"arms": [{"name": "A", "value": float("nan")}, {"name": "B", "value": 1.0}]}, "value"),
        ({"forced_pulls": -1}, "forced_pulls"),
        ({"forced_pulls": 1.5}, "forced_pulls"),
        ({"seed": -3}, "seed"),
        ({"seed": "7"}, "seed"),
        ({"extra": True}, "extra"),
        # text PostgreSQL cannot store (NUL) or UTF-8 cannot encode (a lone surrogate)
        ({"name": "a\u0000b"}, "NUL"),
        ({"description": "x\u0000"}, "NUL"),
        ({"arms": [{"name": "A\ud800", "value": 0.0}, {"name": "B", "value": 1.0}]}, "surrogate"),
        ({"arms": [{"name": "A", "value": 0.0, "description": "\udfff"}, {"name": "B", "value": 1.0}]}, "surrogate"),
    ],
)
def test_invalid_config_is_422_naming_the_field(api: Api, change: dict[str, Any], field: str) -> None:
    r = api.c.post(
        "/experiments",
        content=json.dumps(experiment_body(**change), allow_nan=True),
        headers={**ADMIN, "Content-Type": "application/json"},
    )
    body = assert_problem(r, 422, "validation_error")
    assert field in json.dumps(body["errors"]) + body["detail"], body
    assert "nan" not in r.text.lower().replace("finite", "")
    assert api.c.get("/experiments", headers=ADMIN).json()["total"] == 0


def test_text_outside_the_basic_plane_is_stored_as_sent(api: Api) -> None:
    name = "steps \U0001f3c3 \u00e9tude"
    arms = [{"name": "\U0001f4ac message", "value": 0.0, "description": "d\u00e9fi"}, {"name": "B", "value": 1.0}]
    exp = api.create_experiment(name=name, arms=arms)
    out = api.c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()
    assert out["name"] == name and out["arms"][0]["name"] == arms[0]["name"]
    assert out["arms"][0]["description"] == "d\u00e9fi"


def test_unknown_experiment_is_404(api: Api) -> None:
    assert_problem(api.c.get("/experiments/999", headers=ADMIN), 404, "experiment_not_found")
    assert_problem(api.c.patch("/experiments/999", json={"seed": 1}, headers=ADMIN), 404, "experiment_not_found")
    assert_problem(api.c.post("/experiments/999/keys", headers=ADMIN), 404, "experiment_not_found")
    assert_problem(api.c.get("/experiments/abc", headers=ADMIN), 422, "validation_error")


def test_patch_creates_versions_and_decisions_keep_theirs(api: Api) -> None:
    exp_id, key = api.experiment_with_key(strategy={"kind": "egreedy", "epsilon": 0.11})
    d1 = api.next_arm(key, "p1", "2024-03-01").json()
    assert d1["config_version"] == 1

    r = api.c.patch(f"/experiments/{exp_id}", json={"strategy": {"kind": "ucb1", "c": 100}}, headers=ADMIN)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == 2 and r.json()["strategy"] == {"kind": "ucb1", "c": 100.0}
    assert r.json()["oracle"]["kind"] == "regression"  # untouched fields carry over

    d2 = api.next_arm(key, "p1", "2024-03-02").json()
    assert d2["config_version"] == 2
    again = api.next_arm(key, "p1", "2024-03-01").json()
    assert again == d1  # the earlier decision keeps version 1

    v1 = api.c.get(f"/experiments/{exp_id}/versions/1", headers=ADMIN).json()
    assert v1["strategy"] == {"kind": "egreedy", "epsilon": 0.11} and v1["version"] == 1
    assert_problem(api.c.get(f"/experiments/{exp_id}/versions/9", headers=ADMIN), 404, "version_not_found")

    # metadata only, or an identical config: no new version
    r = api.c.patch(f"/experiments/{exp_id}", json={"description": "x", "seed": 0}, headers=ADMIN)
    assert r.json()["version"] == 2 and r.json()["description"] == "x"

    # renaming / revaluing / appending arms is a new version; removing one is refused
    arms = [{"name": "A2", "value": -0.3}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]
    r = api.c.patch(f"/experiments/{exp_id}", json={"arms": [*arms, {"name": "D", "value": 0.1}]}, headers=ADMIN)
    assert r.json()["version"] == 3 and len(r.json()["arms"]) == 4
    assert_problem(
        api.c.patch(f"/experiments/{exp_id}", json={"arms": arms[:2]}, headers=ADMIN), 422, "arms_removed"
    )
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json={"strategy": None}, headers=ADMIN), 422, "validation_error")
    assert_problem(
        api.c.patch(f"/experiments/{exp_id}", json={"oracle": {"kind": "mean", "x": 1}}, headers=ADMIN),
        422,
        "validation_error",
    )
    # a decision made under version 3 names the arm of version 3
    d3 = api.next_arm(key, "p2", "2024-03-02").json()
    assert d3["config_version"] == 3


def test_patch_name_conflict(api: Api) -> None:
    a = api.create_experiment(name="a")
    api.create_experiment(name="b")
    assert_problem(api.c.patch(f"/experiments/{a['id']}", json={"name": "b"}, headers=ADMIN), 409, "experiment_exists")
    r = api.c.patch(f"/experiments/{a['id']}", json={"name": "c"}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["name"] == "c" and r.json()["version"] == 1


# --- auth ---------------------------------------------------------------------------------------


def test_missing_or_wrong_key_is_401(api: Api) -> None:
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "Basic abc"},
                    {"Authorization": "Bearer stc_000000000000_forged"}):
        r = api.c.get("/experiments", headers=headers)
        assert r.status_code == 401, (headers, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.headers["www-authenticate"] == "Bearer"
        assert r.json()["code"] in {"unauthorized", "invalid_key"}
    r = api.c.post("/players/p/next-arm", headers={"Authorization": "Bearer nope"})
    assert_problem(r, 401, "invalid_key")
    assert_problem(api.c.post("/players/p/next-arm"), 401, "unauthorized")


def test_client_key_cannot_administer_and_admin_cannot_play(api: Api) -> None:
    exp_id, key = api.experiment_with_key()
    assert_problem(api.c.get("/experiments", headers=key), 403, "role_forbidden")
    assert_problem(api.c.post(f"/experiments/{exp_id}/keys", headers=key), 403, "role_forbidden")
    assert_problem(api.c.post("/players/p/next-arm", headers=ADMIN), 403, "role_forbidden")


def test_key_is_checked_before_the_request_is_validated(api: Api) -> None:
    """401 / 403 come before 422: a caller without the right key learns nothing of its request."""
    exp_id, key = api.experiment_with_key()
    bad_patch = {"name": "", "unknown": 1}
    bad_reward = {"decision_id": "", "steps": -1}
    nobody: dict[str, str] = {}
    forged = {"Authorization": "Bearer stc_000000000000_forged"}
    for headers, code in ((nobody, "unauthorized"), (forged, "invalid_key")):
        assert_problem(api.c.patch(f"/experiments/{exp_id}", json=bad_patch, headers=headers), 401, code)
        json_headers = headers | {"Content-Type": "application/json"}
        assert_problem(api.c.post("/experiments", content=b"{not json", headers=json_headers), 401, code)
        assert_problem(api.c.get("/experiments?limit=0", headers=headers), 401, code)
        assert_problem(api.c.post("/players/p/rewards", json=bad_reward, headers=headers), 401, code)
        assert_problem(api.c.post("/players/p/next-arm", json={"date": "yesterday"}, headers=headers), 401, code)
        assert_problem(api.c.get("/players/" + "x" * 200, headers=headers), 401, code)
    # the wrong kind of key: 403, still before 422
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json=bad_patch, headers=key), 403, "role_forbidden")
    assert_problem(api.c.post("/players/p/rewards", json=bad_reward, headers=ADMIN), 403, "role_forbidden")
    # the right key: the validation error itself, and nothing changed
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json=bad_patch, headers=ADMIN), 422, "validation_error")
    as_json = {"Content-Type": "application/json"}
    assert_problem(api.c.post("/experiments", content=b"{not json", headers=ADMIN | as_json), 422, "malformed_json")
    assert_problem(api.c.post("/players/p/rewards", json=bad_reward, headers=key), 422, "validation_error")
    assert api.c.get(f"/experiments/{exp_id}", headers=ADMIN).json()["version"] == 1
    assert_problem(api.c.get("/players/p", headers=key), 404, "player_not_found")


def test_keys_issue_list_revoke(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    r = api.c.post(f"/experiments/{exp_id}/keys", json={"label": "game build 7"}, headers=ADMIN)
    assert r.status_code == 201
    issued = r.json()
    assert issued["key"].startswith(issued["prefix"] + "_") and issued["label"] == "game build 7"
    key = {"Authorization": f"Bearer {issued['key']}"}
    assert api.next_arm(key, "p", "2024-01-01").status_code == 201

    listed = api.c.get(f"/experiments/{exp_id}/keys", headers=ADMIN).json()
    assert [k["id"] for k in listed] == [issued["id"]]
    assert "key" not in listed[0] and listed[0]["revoked"] is False
    assert issued["key"] not in api.c.get(f"/experiments/{exp_id}/keys", headers=ADMIN).text

    r = api.c.delete(f"/experiments/{exp_id}/keys/{issued['id']}", headers=ADMIN)
    assert r.status_code == 204
    assert_problem(api.next_arm(key, "p", "2024-01-02"), 401, "revoked_key")
    assert api.c.delete(f"/experiments/{exp_id}/keys/{issued['id']}", headers=ADMIN).status_code == 204
    assert api.c.get(f"/experiments/{exp_id}/keys", headers=ADMIN).json()[0]["revoked"] is True

    other = api.create_experiment()["id"]
    assert_problem(api.c.delete(f"/experiments/{other}/keys/{issued['id']}", headers=ADMIN), 404, "key_not_found")
    assert_problem(api.c.delete(f"/experiments/{exp_id}/keys/key_nope", headers=ADMIN), 404, "key_not_found")


def test_keys_are_stored_hashed(api: Api, db_url: str) -> None:
    from sqlalchemy import create_engine, text

    exp_id = api.create_experiment()["id"]
    key = api.c.post(f"/experiments/{exp_id}/keys", headers=ADMIN).json()["key"]
    engine = create_engine(db_url)
    with engine.connect() as conn:
        rows = conn.execute(text("SELECT prefix, key_hash FROM api_keys")).all()
    engine.dispose()
    assert len(rows) == 1
    assert key not in rows[0].key_hash and rows[0].prefix in key and len(rows[0].key_hash) == 64


# --- loading at start-up ----------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["json", "yaml"])
def test_experiments_file_at_startup(make_client: Any, tmp_path: Path, fmt: str) -> None:
    spec = [experiment_body(name="from-file"), experiment_body(name="second", strategy={"kind": "ucbt"})]
    path = tmp_path / f"experiments.{fmt}"
    path.write_text(json.dumps(spec) if fmt == "json" else yaml.safe_dump({"experiments": spec}))
    c = make_client(experiments_file=path)
    items = c.get("/experiments", headers=ADMIN).json()["items"]
    assert [(e["name"], e["version"]) for e in items] == [("from-file", 1), ("second", 1)]

    # loading the same file again changes nothing; a changed config becomes version 2
    c2 = make_client(experiments_file=path)
    assert [e["version"] for e in c2.get("/experiments", headers=ADMIN).json()["items"]] == [1, 1]
    spec[0]["strategy"] = {"kind": "edecr", "epsilon": 0.7}
    path.write_text(json.dumps(spec) if fmt == "json" else yaml.safe_dump(spec))
    c3 = make_client(experiments_file=path)
    items = c3.get("/experiments", headers=ADMIN).json()["items"]
    assert [(e["name"], e["version"], e["strategy"]["kind"]) for e in items] == [
        ("from-file", 2, "edecr"),
        ("second", 1, "ucbt"),
    ]
    # the audit log: the creation and the change, by the startup file; a reload that changed nothing: no row
    audit = c3.get(f"/experiments/{items[0]['id']}/audit", headers=ADMIN).json()["items"]
    assert [(a["key_id"], a["action"], a["version_before"], a["version_after"]) for a in audit] == [
        ("STRIDE_EXPERIMENTS_FILE", "experiment.create", None, 1),
        ("STRIDE_EXPERIMENTS_FILE", "experiment.update", 1, 2),
    ]
