"""Key roles: the endpoint x role table (app.api.roles) walked with a key of every role, each
endpoint either accepting the role (not 401 / 403) or refusing it with 403 role_forbidden and a
body that says nothing of the resource; isolation of experiment-scoped keys (404 as for a missing
experiment); the manager's limits; the calling key (GET /key)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.api.roles import ENDPOINT_ROLES, ROLES, WRITES
from tests.service.conftest import ADMIN, Api, assert_problem, experiment_body

PUBLIC = {"healthz", "readyz", "metrics"}  # the probes: no key (the dashboard page is not an API operation)

# A body each write accepts (or, for an allowed role, refuses for a reason that is not the key).
BODIES: dict[str, Any] = {
    "create_experiment": None,  # filled per call: a new name
    "update_experiment": {"description": "changed"},
    "create_key": {"role": "analyst"},
    "evaluate": {"candidates": [{"name": "own", "strategy": {"kind": "egreedy", "epsilon": 0.11},
                                 "oracle": {"kind": "regression", "lags": 7}}]},
    "next_arm": {"date": "2024-03-01"},
    "post_reward": {"decision_id": "dec_unknown", "steps": 10},
}


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def make_key(api: Api, experiment_id: int, role: str, headers: dict[str, str] = ADMIN, **extra: Any) -> dict[str, Any]:
    r = api.c.post(f"/experiments/{experiment_id}/keys", json={"role": role, **extra}, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()  # type: ignore[no-any-return]


def _keys(api: Api, experiment_id: int) -> dict[str, dict[str, str]]:
    keys = {"admin": ADMIN}
    for role in ("manager", "analyst", "client"):
        keys[role] = _bearer(make_key(api, experiment_id, role)["key"])
    return keys


@dataclass(frozen=True)
class Route:
    name: str
    method: str
    path: str


def _routes(client: TestClient) -> dict[str, Route]:
    """Every operation of the app's OpenAPI document by operationId."""
    doc = client.get("/openapi.json").json()
    return {op["operationId"]: Route(op["operationId"], method.upper(), path)
            for path, ops in doc["paths"].items() for method, op in ops.items()}


def _call(c: TestClient, route: Route, experiment_id: int, headers: dict[str, str]) -> Any:
    path = route.path.format(experiment_id=experiment_id, version=1, player_id="p1",
                             decision_id="dec_unknown", key_id="key_unknown")
    body = BODIES.get(route.name)
    if route.name == "create_experiment":
        body = experiment_body()
    return c.request(route.method, path, json=body, headers=headers)


def test_every_keyed_endpoint_is_in_the_table_and_nothing_else(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    names = set(_routes(client))
    assert set(ENDPOINT_ROLES) == names - PUBLIC
    for path, ops in doc["paths"].items():
        for op in ops.values():
            keyed = op["operationId"] in ENDPOINT_ROLES
            assert ("security" in op) == keyed, path
            assert op.get("x-roles") == (list(ENDPOINT_ROLES[op["operationId"]]) if keyed else None), path
    assert set(ENDPOINT_ROLES) >= WRITES
    for roles in ENDPOINT_ROLES.values():
        assert roles and set(roles) <= set(ROLES) and list(roles) == sorted(roles, key=ROLES.index)


def test_every_endpoint_with_every_role(api: Api, make_client: Any) -> None:
    c = make_client(worker_processes=0)  # the evaluation in this process (no worker to start)
    api = Api(c)
    exp = api.create_experiment(name="walked")
    keys = _keys(api, exp["id"])
    for name, route in _routes(c).items():
        if name in PUBLIC:
            continue
        for role in ROLES:
            r = _call(c, route, exp["id"], keys[role])
            if role in ENDPOINT_ROLES[name]:
                assert r.status_code not in (401, 403), (name, role, r.status_code, r.text)
                if role == "analyst" and name in WRITES:
                    raise AssertionError(f"{name} accepts analyst keys")  # read only
            else:
                body = assert_problem(r, 403, "role_forbidden")
                assert set(body) == {"type", "title", "status", "detail", "instance", "code"}, (name, role, body)
                assert "walked" not in r.text and "experiment_not_found" not in r.text
                assert body["detail"].startswith(f"this endpoint does not accept {role} keys"), body
    # The walk's writes with allowed keys went through (the endpoint did its work).
    assert c.get(f"/experiments/{exp['id']}", headers=ADMIN).json()["description"] == "changed"


def test_refused_role_comes_before_validation_and_scope(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    analyst = _bearer(make_key(api, exp_id, "analyst")["key"])
    # An invalid body and an experiment that does not exist: still 403, nothing else said.
    r = api.c.patch("/experiments/999999", json={"arms": "nope"}, headers=analyst)
    assert_problem(r, 403, "role_forbidden")
    r = api.c.post("/players/p/next-arm", json={"date": "not a date"}, headers=analyst)
    assert_problem(r, 403, "role_forbidden")


def _missing_like(a: Any, a_id: int, b: Any, b_id: int) -> None:
    """``a`` and ``b`` are the same 404 apart from the experiment id they name."""
    ja = assert_problem(a, 404, "experiment_not_found")
    assert_problem(b, 404, "experiment_not_found")
    assert a.text.replace(str(a_id), "ID") == b.text.replace(str(b_id), "ID")
    assert ja["detail"] == f"no experiment {a_id}"


ISOLATION_CALLS: list[tuple[str, str, Any]] = [
    ("get", "/experiments/{e}", None),
    ("get", "/experiments/{e}/versions/1", None),
    ("get", "/experiments/{e}/report", None),
    ("get", "/experiments/{e}/export", None),
    ("get", "/experiments/{e}/export?records=audit", None),
    ("get", "/experiments/{e}/priors", None),
    ("get", "/experiments/{e}/audit", None),
    ("post", "/experiments/{e}/evaluate", BODIES["evaluate"]),
    ("patch", "/experiments/{e}", {"description": "x"}),
    ("post", "/experiments/{e}/keys", {"role": "client"}),
    ("get", "/experiments/{e}/keys", None),
    ("delete", "/experiments/{e}/keys/key_x", None),
    ("post", "/experiments/{e}/priors", None),
    ("post", "/experiments/{e}/players/p1/decisions/dec_x/void", None),
]


@pytest.mark.parametrize("role", ["manager", "analyst"])
def test_a_key_of_one_experiment_sees_nothing_of_another(api: Api, role: str) -> None:
    one, two = api.create_experiment(name="one")["id"], api.create_experiment(name="two-secret")["id"]
    key = _bearer(make_key(api, one, role)["key"])
    missing = 10**9
    refused = 0
    for method, path, body in ISOLATION_CALLS:
        own = api.c.request(method, path.format(e=one), json=body, headers=key)
        other = api.c.request(method, path.format(e=two), json=body, headers=key)
        if own.status_code == 403:  # the role is refused: the same 403 whatever the experiment
            assert_problem(own, 403, "role_forbidden")
            assert own.text.replace(f"/{one}", "/ID") == other.text.replace(f"/{two}", "/ID")
            refused += 1
            continue
        # The experiment's own is answered (not 404 for the experiment); another, as a missing one.
        assert own.status_code != 401 and '"experiment_not_found"' not in own.text, (path, own.text)
        absent = api.c.request(method, path.format(e=missing), json=body, headers=key)
        _missing_like(other, two, absent, missing)
        assert "two-secret" not in other.text
    assert refused == (0 if role == "manager" else 6)
    listed = api.c.get("/experiments", headers=key).json()
    assert [e["id"] for e in listed["items"]] == [one] and listed["total"] == 1
    assert api.c.get(f"/experiments/{two}", headers=ADMIN).json()["description"] is None  # untouched


def test_a_client_key_of_one_experiment_cannot_read_any(api: Api) -> None:
    one, client = api.experiment_with_key()
    for method, path, body in ISOLATION_CALLS:
        assert_problem(api.c.request(method, path.format(e=one), json=body, headers=client), 403, "role_forbidden")


def test_an_analyst_key_of_every_experiment_reads_them_all(api: Api) -> None:
    from app.services import keys as keys_service

    one, two = api.create_experiment()["id"], api.create_experiment()["id"]
    state = api.c.app.state  # type: ignore[attr-defined]
    with state.db.transaction() as session:
        created = keys_service.create_key(session, "analyst", None, "all", state.clock())
    key = _bearer(created.key)
    assert [e["id"] for e in api.c.get("/experiments", headers=key).json()["items"]] == [one, two]
    for e in (one, two):
        assert api.c.get(f"/experiments/{e}/report", headers=key).status_code == 200
    assert_problem(api.c.patch(f"/experiments/{one}", json={"description": "x"}, headers=key), 403, "role_forbidden")


def test_a_manager_issues_and_revokes_client_and_analyst_keys_only(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    manager = make_key(api, exp_id, "manager")
    other_manager = make_key(api, exp_id, "manager")
    mkey = _bearer(manager["key"])
    for role in ("client", "analyst"):
        made = make_key(api, exp_id, role, headers=mkey)
        assert made["role"] == role and made["experiment_id"] == exp_id
        r = api.c.delete(f"/experiments/{exp_id}/keys/{made['id']}", headers=mkey)
        assert r.status_code == 204
        assert api.c.get("/experiments", headers=_bearer(made["key"])).status_code == 401
    before = api.c.get(f"/experiments/{exp_id}/keys", headers=mkey).json()
    assert_problem(api.c.post(f"/experiments/{exp_id}/keys", json={"role": "manager"}, headers=mkey), 403,
                   "role_forbidden")
    assert_problem(api.c.delete(f"/experiments/{exp_id}/keys/{other_manager['id']}", headers=mkey), 403,
                   "role_forbidden")
    assert api.c.get(f"/experiments/{exp_id}/keys", headers=mkey).json() == before  # nothing changed
    assert api.c.get(f"/experiments/{exp_id}", headers=_bearer(other_manager["key"])).status_code == 200
    # an admin key cannot be made through the API (the command line makes global keys)
    r = api.c.post(f"/experiments/{exp_id}/keys", json={"role": "admin"}, headers=ADMIN)
    assert_problem(r, 422, "validation_error")


def test_the_calling_key_describes_itself(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    for role in ("manager", "analyst", "client"):
        made = make_key(api, exp_id, role, label=f"{role} key")
        me = api.c.get("/key", headers=_bearer(made["key"])).json()
        assert me["id"] == made["id"] and me["role"] == role and me["experiment_id"] == exp_id
        assert me["label"] == f"{role} key" and "key" not in me
        assert me["operations"] == [op for op, roles in ENDPOINT_ROLES.items() if role in roles]
    me = api.c.get("/key", headers=ADMIN).json()
    assert me["id"] == "STRIDE_ADMIN_KEY" and me["role"] == "admin" and me["operations"] == [
        op for op, roles in ENDPOINT_ROLES.items() if "admin" in roles]
    assert "next_arm" not in me["operations"]
    assert_problem(api.c.get("/key"), 401, "unauthorized")
