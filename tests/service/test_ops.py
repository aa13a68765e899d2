"""Health, readiness, metrics and the OpenAPI contract."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient

from app.main import create_app
from sim.harness.server import free_port
from tests.service.conftest import ADMIN, Api, assert_problem, make_settings


def test_healthz_and_readyz(api: Api) -> None:
    assert api.c.get("/healthz").json() == {"status": "ok"}
    r = api.c.get("/readyz")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["status"] == "ready" and body["revision"] == body["head"] is not None


def test_readyz_reports_pending_migrations(tmp_path: Path) -> None:
    settings = make_settings(f"sqlite:///{tmp_path / 'fresh.db'}", tmp_path, migrate_on_startup=False)
    with TestClient(create_app(settings)) as c:
        body = assert_problem(c.get("/readyz"), 503, "migrations_pending")
        assert body["revision"] is None and body["head"]
        assert c.get("/healthz").status_code == 200


def test_readyz_reports_unreachable_database(tmp_path: Path) -> None:
    url = f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/nowhere?connect_timeout=2"
    settings = make_settings(url, tmp_path, migrate_on_startup=False)
    with TestClient(create_app(settings)) as c:
        assert_problem(c.get("/readyz"), 503, "database_unavailable")


def _sample(text: str, name: str, **labels: str) -> float:
    for line in text.splitlines():
        if not line.startswith(name + "{"):
            continue
        found = dict(re.findall(r'(\w+)="([^"]*)"', line[: line.rindex("}")]))
        if all(found.get(k) == v for k, v in labels.items()):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_metrics(api: Api) -> None:
    exp_id, key = api.experiment_with_key()
    arms = []
    for day in ("2024-01-01", "2024-01-02", "2024-01-03"):
        d = api.next_arm(key, "p", day).json()
        arms.append(d["arm"]["name"])
        api.reward(key, "p", d["decision_id"], 100)
    api.next_arm(key, "p", "2024-01-03")  # a replay is not a new decision
    api.reward(key, "p", d["decision_id"], 100)  # unchanged
    api.c.get("/nope")
    r = api.c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    route = "/players/{player_id}/next-arm"
    assert _sample(text, "stride_http_requests_total", method="POST", route=route, status="201") == 3
    assert _sample(text, "stride_http_requests_total", method="POST", route=route, status="200") == 1
    assert _sample(text, "stride_http_requests_total", method="GET", route="unmatched", status="404") == 1
    assert _sample(text, "stride_http_request_duration_seconds_count", method="POST", route=route) == 4
    for arm in set(arms):
        assert _sample(text, "stride_decisions_total", experiment=str(exp_id), arm=arm) == arms.count(arm)
    assert _sample(text, "stride_rewards_total", experiment=str(exp_id), status="stored") == 3
    assert _sample(text, "stride_rewards_total", experiment=str(exp_id), status="unchanged") == 1


def test_openapi_documents_every_endpoint(api: Api) -> None:
    doc: dict[str, Any] = api.c.get("/openapi.json").json()
    paths = doc["paths"]
    expected = {
        ("post", "/experiments"), ("get", "/experiments"), ("get", "/experiments/{experiment_id}"),
        ("patch", "/experiments/{experiment_id}"), ("get", "/experiments/{experiment_id}/versions/{version}"),
        ("post", "/experiments/{experiment_id}/keys"), ("get", "/experiments/{experiment_id}/keys"),
        ("delete", "/experiments/{experiment_id}/keys/{key_id}"),
        ("post", "/experiments/{experiment_id}/players/{player_id}/decisions/{decision_id}/void"),
        ("post", "/players/{player_id}/next-arm"), ("post", "/players/{player_id}/rewards"),
        ("get", "/players/{player_id}"), ("get", "/players/{player_id}/history"),
        ("delete", "/players/{player_id}"), ("get", "/healthz"), ("get", "/readyz"), ("get", "/metrics"),
    }
    present = {(m, p) for p, ops in paths.items() for m in ops}
    assert expected <= present, expected - present
    for method, path in expected - {("get", "/healthz"), ("get", "/readyz"), ("get", "/metrics")}:
        op = paths[path][method]
        assert {"401", "422"} <= set(op["responses"]), (method, path)
        assert op["responses"]["401"]["content"]["application/problem+json"]["schema"]["$ref"].endswith("/Problem")
        assert op.get("security"), (method, path)
    reward = paths["/players/{player_id}/rewards"]["post"]
    assert {"200", "201", "404", "409", "422"} <= set(reward["responses"])
    steps = doc["components"]["schemas"]["RewardRequest"]["properties"]["steps"]
    assert steps["type"] == "integer" and steps["minimum"] == 0
    assert doc["components"]["schemas"]["RewardRequest"]["additionalProperties"] is False
    next_arm = paths["/players/{player_id}/next-arm"]["post"]
    assert {"200", "201", "409"} <= set(next_arm["responses"])
    decision = doc["components"]["schemas"]["DecisionOut"]["properties"]
    assert {"decision_id", "arm", "day", "propensity", "config_version"} <= set(decision)
    for name in ("MeanOracleConfig", "RegressionOracleConfig", "EGreedyConfig", "EDecrConfig", "UCB1Config",
                 "UCBTConfig"):  # the unions' discriminator must be sent, as validation requires
        assert doc["components"]["schemas"][name]["required"][0] == "kind", name
    create = doc["components"]["schemas"]["ExperimentCreate"]["properties"]
    assert "discriminator" in create["strategy"] or "oneOf" in create["strategy"]


def test_admin_key_from_environment_only_when_set(tmp_path: Path, db_url: str) -> None:
    with TestClient(create_app(make_settings(db_url, tmp_path, admin_key=None))) as c:
        assert_problem(c.get("/experiments", headers=ADMIN), 401, "invalid_key")


def test_openapi_carries_the_configured_maxima(make_client: Any) -> None:
    """The document is this deployment's contract: what it says is valid is accepted, one more is 422."""
    api = Api(make_client(history_page_max=7, max_steps=1234))
    doc: dict[str, Any] = api.c.get("/openapi.json").json()
    (limit,) = [p for p in doc["paths"]["/players/{player_id}/history"]["get"]["parameters"] if p["name"] == "limit"]
    assert limit["schema"]["maximum"] == 7
    assert doc["components"]["schemas"]["RewardRequest"]["properties"]["steps"]["maximum"] == 1234
    _, key = api.experiment_with_key()
    decision = api.next_arm(key, "p", "2024-01-01").json()
    assert_problem(api.reward(key, "p", decision["decision_id"], 1235), 422, "validation_error")
    assert api.reward(key, "p", decision["decision_id"], 1234).status_code == 201
    assert api.c.get("/players/p/history?limit=7", headers=key).status_code == 200
    assert_problem(api.c.get("/players/p/history?limit=8", headers=key), 422, "validation_error")
