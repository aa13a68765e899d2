"""The OpenAPI document: the committed docs/openapi.json is what the app serves, it is valid
OpenAPI 3.1, it follows the rules that keep it consumable by client generators
(app.api.openapi), and the requests those rules re-express keep their meaning."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from openapi_spec_validator import OpenAPIV31SpecValidator, validate

from app import cli
from app.api.openapi import OPTIONAL_BODY_NOTE, misplaced_defaults
from app.main import create_app
from app.settings import Settings
from tests.service.conftest import ADMIN, Api, assert_problem

COMMITTED = Path(__file__).resolve().parents[2] / "docs" / "openapi.json"
REGENERATE = "python -m app.cli openapi"


@pytest.fixture(scope="module")
def served() -> dict[str, Any]:
    doc: dict[str, Any] = TestClient(create_app(Settings())).get("/openapi.json").json()
    return doc


def _operations(doc: dict[str, Any]) -> list[tuple[str, str, dict[str, Any]]]:
    return [(method, path, op) for path, ops in doc["paths"].items() for method, op in ops.items()]


def _ref(doc: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    target: dict[str, Any] = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    return target


def test_committed_document_is_the_served_one(served: dict[str, Any]) -> None:
    committed = json.loads(COMMITTED.read_text(encoding="utf-8"))
    assert committed == served, f"docs/openapi.json is out of date: regenerate it with `{REGENERATE}`"


def test_regenerate_command_writes_the_served_document(served: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "openapi.json"
    assert cli.main(["openapi", "--output", str(out)]) == 0
    assert json.loads(out.read_text(encoding="utf-8")) == served


def test_document_is_valid_openapi_3_1(served: dict[str, Any]) -> None:
    assert served["openapi"].startswith("3.1")
    validate(served, cls=OpenAPIV31SpecValidator)


def test_no_default_on_a_union_or_model_property(served: dict[str, Any]) -> None:
    assert misplaced_defaults(served) == []
    create = served["components"]["schemas"]["ExperimentCreate"]["properties"]
    assert "default" not in create["oracle"] and "oneOf" in create["oracle"]
    assert create["forced_pulls"]["default"] == 1  # scalar defaults stay


def test_misplaced_defaults_are_found_anywhere() -> None:
    one_of = {"oneOf": [{"$ref": "#/components/schemas/A"}], "default": {"kind": "a"}}
    doc = {
        "components": {"schemas": {
            "Ok": {"properties": {"n": {"type": "integer", "default": 1}, "s": {"type": "string"}}},
            "Bad": {"properties": {"u": one_of, "inner": {"type": "object", "properties": {
                "r": {"$ref": "#/components/schemas/A", "default": None},
                "o": {"type": "object", "default": {}}}}}},
        }},
        "paths": {"/x": {"get": {"parameters": [{"name": "q", "in": "query",
                                                "schema": {"type": "array", "default": [1]}}]}}},
    }
    assert misplaced_defaults(doc) == [
        "#/components/schemas/Bad/properties/u",
        "#/components/schemas/Bad/properties/inner/properties/r",
        "#/components/schemas/Bad/properties/inner/properties/o",
        "#/paths/~1x/get/parameters/0/schema",
    ]


def test_optional_bodies_are_plain_models(served: dict[str, Any]) -> None:
    optional = [(m, p, op["requestBody"]) for m, p, op in _operations(served)
                if "requestBody" in op and not op["requestBody"].get("required")]
    assert {(m, p) for m, p, _ in optional} >= {("post", "/players/{player_id}/next-arm"),
                                                ("post", "/experiments/{experiment_id}/keys")}
    for method, path, body in optional:
        schema = body["content"]["application/json"]["schema"]
        assert set(schema) == {"$ref"}, (method, path, schema)
        assert not _ref(served, schema).get("required"), (method, path)  # {} is a valid body
        assert body["description"] == OPTIONAL_BODY_NOTE


def test_every_keyed_operation_declares_its_problems(served: dict[str, Any]) -> None:
    names = []
    for method, path, op in _operations(served):
        names.append(op["operationId"])
        assert re.fullmatch(r"[a-z][a-z0-9_]*", op["operationId"]), op["operationId"]
        if not op.get("security"):
            continue
        takes_input = bool(op.get("parameters") or op.get("requestBody"))  # else it cannot be a 422
        for status in ("401", "403", "422", "429", "503") if takes_input else ("401", "403", "429", "503"):
            content = op["responses"][status]["content"]
            assert content == {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}, (
                method, path, status)
    assert len(names) == len(set(names))


def test_oracle_default_stated_is_the_one_applied(api: Api, served: dict[str, Any]) -> None:
    note = served["components"]["schemas"]["ExperimentCreate"]["properties"]["oracle"]["description"]
    stated = json.loads(re.search(r"`(.*)`", note).group(1))  # type: ignore[union-attr]
    body = {"name": "no-oracle", "arms": [{"name": "A", "value": 0}, {"name": "B", "value": 1}],
            "strategy": {"kind": "egreedy"}}
    r = api.c.post("/experiments", json=body, headers=ADMIN)
    assert r.status_code == 201, r.text
    assert r.json()["oracle"] == stated
    assert r.json()["forced_pulls"] == 1


def test_optional_bodies_keep_their_meaning(api: Api) -> None:
    exp_id = api.create_experiment()["id"]
    url = f"/experiments/{exp_id}/keys"
    answers = [
        api.c.post(url, headers=ADMIN),  # no body
        api.c.post(url, content=b"", headers={**ADMIN, "Content-Type": "application/json"}),
        api.c.post(url, content=b"null", headers={**ADMIN, "Content-Type": "application/json"}),
        api.c.post(url, json={}, headers=ADMIN),
    ]
    assert [r.status_code for r in answers] == [201] * 4, [r.text for r in answers]
    assert [r.json()["label"] for r in answers] == [None] * 4
    assert api.c.post(url, json={"label": "x"}, headers=ADMIN).json()["label"] == "x"
    assert_problem(api.c.post(url, json={"labels": "x"}, headers=ADMIN), 422, "validation_error")

    key = {"Authorization": f"Bearer {answers[0].json()['key']}"}
    first = api.c.post("/players/p/next-arm", headers=key)  # no body: today (UTC)
    assert first.status_code == 201, first.text
    same = [
        api.c.post("/players/p/next-arm", content=b"", headers={**key, "Content-Type": "application/json"}),
        api.c.post("/players/p/next-arm", content=b"null", headers={**key, "Content-Type": "application/json"}),
        api.c.post("/players/p/next-arm", json={}, headers=key),
        api.c.post("/players/p/next-arm", json={"date": first.json()["date"]}, headers=key),
    ]
    assert [r.status_code for r in same] == [200] * 4, [r.text for r in same]
    assert {r.json()["decision_id"] for r in same} == {first.json()["decision_id"]}
