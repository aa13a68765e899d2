"""Evaluate, export and report on both databases, checked against the history endpoint and the
core's single-player path (an independent computation), plus the bad-input cases."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import math
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.bandit import BanditConfig, Policy
from tests.service.conftest import ADMIN, Api, assert_problem

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": 0.0}, {"name": "C", "value": 0.1}]
LOGGING = {"strategy": {"kind": "egreedy", "epsilon": 0.3}, "oracle": {"kind": "mean"}, "min_propensity": 0.05}
START = dt.date(2026, 3, 2)
PLAYERS, DAYS = 6, 9


def _steps(player: int, day: int, arm: int) -> int:
    return 3000 + 400 * arm + 37 * player + 11 * ((player * 7 + day * 3) % 5)


def _missing(player: int, day: int) -> bool:
    return (player + 2 * day) % 5 == 0


def _replay(api: Api, **overrides: Any) -> tuple[int, dict[str, str]]:
    exp_id, key = api.experiment_with_key(arms=ARMS, **{**LOGGING, **overrides})
    for day in range(DAYS):
        for p in range(PLAYERS):
            r = api.next_arm(key, f"p{p}", (START + dt.timedelta(days=day)).isoformat())
            assert r.status_code in (200, 201), r.text
            if not _missing(p, day):
                d = r.json()
                assert api.reward(key, f"p{p}", d["decision_id"], _steps(p, day, d["arm"]["index"])).status_code == 201
    return exp_id, key


def _history(client: TestClient, key: dict[str, str]) -> dict[str, list[dict[str, Any]]]:
    out = {}
    for p in range(PLAYERS):
        r = client.get(f"/players/p{p}/history", params={"limit": 500}, headers=key)
        assert r.status_code == 200, r.text
        out[f"p{p}"] = r.json()["items"]
    return out


def _decision_rows(db_url: str) -> list[tuple[Any, ...]]:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(text("SELECT * FROM decisions ORDER BY id")).all()]
    finally:
        engine.dispose()


@pytest.fixture
def study(api: Api, client: TestClient) -> tuple[int, dict[str, list[dict[str, Any]]]]:
    exp_id, key = _replay(api)
    return exp_id, _history(client, key)


def _mean_se(values: list[float]) -> tuple[float, float]:
    n = len(values)
    mean = sum(values) / n
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)


def test_report_matches_the_history(client: TestClient, study: Any, db_url: str) -> None:
    exp_id, history = study
    before = _decision_rows(db_url)
    r = client.get(f"/experiments/{exp_id}/report", headers=ADMIN)
    assert r.status_code == 200, r.text
    assert client.get(f"/experiments/{exp_id}/export", headers=ADMIN).status_code == 200
    assert _decision_rows(db_url) == before  # neither report nor export writes
    rep = r.json()
    rows = [d for items in history.values() for d in items]
    assert (rep["players"], rep["decisions"]) == (PLAYERS, PLAYERS * DAYS)
    assert rep["rewards"] == sum(d["steps"] is not None for d in rows)
    [version] = rep["versions"]
    assert version["version"] == 1 and version["arms"] == ["A", "B", "C"]
    assert [d["day"] for d in version["days"]] == list(range(1, DAYS + 1))
    for day in version["days"]:
        today = [d for d in rows if d["day"] == day["day"]]
        steps = [d["steps"] for d in today if d["steps"] is not None]
        mean, se = _mean_se(steps)
        assert day["decisions"] == len(today) and day["rewards"] == len(steps)
        assert day["missing_share"] == pytest.approx(1 - len(steps) / len(today))
        assert day["mean_steps"] == pytest.approx(mean) and day["se"] == pytest.approx(se)
        assert day["arm_shares"] == pytest.approx([sum(d["arm"]["index"] == a for d in today) / len(today) for a in range(3)])
        assert day["min_propensity"] == pytest.approx(min(d["propensity"] for d in today))
        assert day["mean_propensity"] == pytest.approx(sum(d["propensity"] for d in today) / len(today))
    for arm in rep["arms"]:
        mine = [d for d in rows if d["arm"]["index"] == arm["index"]]
        steps = [d["steps"] for d in mine if d["steps"] is not None]
        assert (arm["decisions"], arm["rewards"]) == (len(mine), len(steps))
        if len(steps) > 1:
            assert arm["mean_steps"] == pytest.approx(_mean_se(steps)[0])
            assert arm["se"] == pytest.approx(_mean_se(steps)[1])


def _expected_rows(history: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    return [
        {"player_id": p, "day": d["day"], "date": d["date"], "arm_index": d["arm"]["index"], "arm_name": d["arm"]["name"],
         "probabilities": d["probabilities"], "propensity": d["propensity"], "reason": d["reason"],
         "config_version": d["config_version"], "steps": d["steps"], "created_at": d["created_at"],
         "rewarded_at": d["rewarded_at"], "available_arms": d["available_arms"],  # None: every arm
         "delivered": d["delivered"], "delivered_at": d["delivered_at"], "plan_id": d["plan_id"],
         "context": d["context"]}
        for p, items in history.items() for d in items
    ]


def _instant(value: str | None) -> dt.datetime | None:
    return None if value is None else dt.datetime.fromisoformat(value.replace("Z", "+00:00"))


def _same(got: dict[str, Any], want: dict[str, Any]) -> None:
    for k in ("created_at", "rewarded_at"):
        assert _instant(got.pop(k)) == _instant(want.pop(k))
    assert got == want


def test_export_is_every_decision_of_the_experiment(make_client: Callable[..., TestClient]) -> None:
    client = make_client(export_batch=7)  # pages end inside a player's days
    api = Api(client)
    _replay(api)  # another experiment's decisions stay out
    exp_id, key = _replay(api)
    history = _history(client, key)
    want = sorted(_expected_rows(history), key=lambda r: (r["player_id"], r["day"]))
    r = client.get(f"/experiments/{exp_id}/export", params={"format": "jsonl"}, headers=ADMIN)
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    assert r.headers["content-disposition"] == f'attachment; filename="experiment-{exp_id}-decisions.jsonl"'
    got = sorted((json.loads(line) for line in r.text.splitlines()), key=lambda r: (r["player_id"], r["day"]))
    assert len(got) == len(want) == PLAYERS * DAYS
    for g, w in zip(got, want, strict=True):
        _same(g, dict(w))
    r = client.get(f"/experiments/{exp_id}/export", params={"format": "csv"}, headers=ADMIN)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    reader = csv.DictReader(io.StringIO(r.text))
    assert reader.fieldnames == list(want[0])
    rows = sorted(reader, key=lambda r: (r["player_id"], int(r["day"])))
    assert len(rows) == len(want)
    for g, w in zip(rows, want, strict=True):
        assert json.loads(g["probabilities"]) == w["probabilities"]
        assert g["steps"] == ("" if w["steps"] is None else str(w["steps"]))
        assert (g["player_id"], int(g["day"]), g["date"], g["arm_name"]) == (w["player_id"], w["day"], w["date"], w["arm_name"])
        assert float(g["propensity"]) == w["propensity"] and g["reason"] == w["reason"]
        assert _instant(g["created_at"]) == _instant(w["created_at"])
        assert _instant(g["rewarded_at"] or None) == _instant(w["rewarded_at"])


def _single_player_ips(history: dict[str, list[dict[str, Any]]], target: BanditConfig) -> tuple[float, float]:
    """IPS and the logged mean from the history endpoint, with the core's single-player path."""
    policy = Policy(target)
    terms, rewards = [], []
    for items in history.values():
        for j, d in enumerate(items):
            if d["steps"] is None:
                continue
            before = items[:j]
            state = policy.fold_one([x["arm"]["index"] for x in before],
                                    [0.0 if x["steps"] is None else float(x["steps"]) for x in before],
                                    [x["steps"] is not None for x in before])
            pi = policy.decide_one(state, d["day"], 0.5, 0.5, [0.5] * policy.n_arms).probabilities
            terms.append(pi[d["arm"]["index"]] / d["propensity"] * d["steps"])
            rewards.append(d["steps"])
    return sum(terms) / len(terms), sum(rewards) / len(rewards)


def test_evaluate_matches_an_independent_computation(client: TestClient, study: Any, db_url: str) -> None:
    exp_id, history = study
    before = _decision_rows(db_url)
    body = {"candidates": [
        {"name": "logging", **LOGGING},
        {"name": "ucbt", "strategy": {"kind": "ucbt"}, "min_propensity": 0.1},
        {"name": "greedy", "strategy": {"kind": "egreedy", "epsilon": 0.0}},
    ]}
    r = client.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN)
    assert r.status_code == 200, r.text
    out = r.json()
    rewarded = sum(d["steps"] is not None for items in history.values() for d in items)
    assert out["decisions"] == rewarded and out["players"] == PLAYERS and out["excluded_without_probabilities"] == 0
    logging, ucbt, greedy = out["candidates"]
    _, logged_mean = _single_player_ips(history, BanditConfig(arm_values=(-0.2, 0.0, 0.1), **LOGGING))
    assert out["logged"]["mean_steps"] == pytest.approx(logged_mean)
    # the logging policy evaluated on its own log: every weight is 1
    assert logging["ips"]["estimate"] == pytest.approx(logged_mean) and logging["ess"] == pytest.approx(rewarded)
    ucbt_cfg = BanditConfig(arm_values=(-0.2, 0.0, 0.1), strategy={"kind": "ucbt"}, min_propensity=0.1)
    assert ucbt["ips"]["estimate"] == pytest.approx(_single_player_ips(history, ucbt_cfg)[0])
    for est in ("ips", "snips", "dr"):
        e = ucbt[est]
        assert e["se"] > 0 and e["ci95"][0] < e["estimate"] < e["ci95"][1]
    assert ucbt["unsupported_share"] == 0
    # greedy puts probability 1 on one arm; the floored logging policy supports every arm
    assert greedy["unsupported_share"] == 0 and greedy["ess"] < rewarded
    assert _decision_rows(db_url) == before  # nothing written


def test_evaluate_unsupported_target_is_not_identifiable(api: Api, client: TestClient) -> None:
    exp_id, _ = _replay(api, strategy={"kind": "egreedy", "epsilon": 0.0}, min_propensity=0.0)
    body = {"candidates": [{"name": "explore", "strategy": {"kind": "egreedy", "epsilon": 0.5}}]}
    out = client.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN).json()
    [c] = out["candidates"]
    assert c["unsupported_share"] > 0
    assert c["ips"] == c["snips"] == c["dr"] == {"estimate": None, "se": None, "ci95": None}
    assert c["dm"]["estimate"] is not None


@pytest.mark.slow
def test_evaluate_leaves_out_decisions_without_a_distribution(client: TestClient, study: Any, db_url: str) -> None:
    exp_id, history = study
    engine = create_engine(db_url)
    with engine.begin() as conn:  # as decisions made before the column existed
        conn.execute(text("UPDATE decisions SET probabilities = NULL, reason = NULL WHERE day <= 2"))
    engine.dispose()
    body = {"candidates": [{"name": "logging", **LOGGING}]}
    out = client.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN).json()
    early = sum(d["steps"] is not None and d["day"] <= 2 for items in history.values() for d in items)
    total = sum(d["steps"] is not None for items in history.values() for d in items)
    assert out["excluded_without_probabilities"] == early > 0
    assert out["decisions"] == total - early


def test_evaluate_without_rewards_has_no_estimates(api: Api, client: TestClient) -> None:
    exp_id, key = api.experiment_with_key(arms=ARMS, **LOGGING)
    assert api.next_arm(key, "p0", START.isoformat()).status_code == 201
    body = {"candidates": [{"name": "logging", **LOGGING}]}
    for eid in (exp_id, api.create_experiment()["id"]):  # one unrewarded decision; none at all
        r = client.post(f"/experiments/{eid}/evaluate", json=body, headers=ADMIN)
        assert r.status_code == 200, r.text
        out = r.json()
        assert out["decisions"] == 0 and out["logged"] == {"mean_steps": None, "se": None}
        assert out["candidates"][0]["dr"]["estimate"] is None and out["candidates"][0]["ess"] is None


def test_study_endpoints_refuse_bad_requests(make_client: Callable[..., TestClient]) -> None:
    client = make_client(evaluate_max_decisions=10)
    api = Api(client)
    exp_id, key = _replay(api)
    good = {"candidates": [{"name": "logging", **LOGGING}]}
    for method, path, kw in (
        ("post", f"/experiments/{exp_id}/evaluate", {"json": good}),
        ("get", f"/experiments/{exp_id}/export", {}),
        ("get", f"/experiments/{exp_id}/report", {}),
    ):
        assert_problem(getattr(client, method)(path, headers=key, **kw), 403, "role_forbidden")
        assert_problem(getattr(client, method)(path, **kw), 401, "unauthorized")
        assert_problem(getattr(client, method)(path.replace(f"/{exp_id}/", "/99999/"), headers=ADMIN, **kw),
                       404, "experiment_not_found")
    too_large = assert_problem(client.post(f"/experiments/{exp_id}/evaluate", json=good, headers=ADMIN),
                               413, "evaluation_too_large")
    assert too_large["decisions"] == PLAYERS * DAYS and too_large["max_decisions"] == 10
    floor = {"candidates": [{"name": "x", "strategy": {"kind": "egreedy", "epsilon": 0.1}, "min_propensity": 0.4}]}
    body = assert_problem(client.post(f"/experiments/{exp_id}/evaluate", json=floor, headers=ADMIN), 422, "validation_error")
    assert body["errors"][0]["loc"] == ["body", "candidates", 0, "min_propensity"]
    unknown = {"candidates": [{"name": "x", "strategy": {"kind": "softmax"}}]}
    body = assert_problem(client.post(f"/experiments/{exp_id}/evaluate", json=unknown, headers=ADMIN), 422, "validation_error")
    assert body["errors"][0]["loc"][:4] == ["body", "candidates", 0, "strategy"]
    twice = {"candidates": [good["candidates"][0], good["candidates"][0]]}
    assert_problem(client.post(f"/experiments/{exp_id}/evaluate", json=twice, headers=ADMIN), 422, "validation_error")
    version = {**good, "version": 7}
    assert_problem(client.post(f"/experiments/{exp_id}/evaluate", json=version, headers=ADMIN), 404, "version_not_found")
    assert_problem(client.get(f"/experiments/{exp_id}/export", params={"format": "xml"}, headers=ADMIN),
                   422, "validation_error")


def test_evaluate_one_version_with_its_arms(api: Api, client: TestClient) -> None:
    exp_id, key = _replay(api)
    r = client.patch(f"/experiments/{exp_id}", json={"arms": [*ARMS, {"name": "D", "value": 0.3}]}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["version"] == 2
    d = api.next_arm(key, "p0", (START + dt.timedelta(days=DAYS)).isoformat()).json()
    assert api.reward(key, "p0", d["decision_id"], 5000).status_code == 201
    body = {"candidates": [{"name": "logging", **LOGGING}]}
    v1 = client.post(f"/experiments/{exp_id}/evaluate", json={**body, "version": 1}, headers=ADMIN).json()
    v2 = client.post(f"/experiments/{exp_id}/evaluate", json={**body, "version": 2}, headers=ADMIN).json()
    assert v2["decisions"] == 1 and v1["decisions"] > 1 and v1["version"] == 1
    rep = client.get(f"/experiments/{exp_id}/report", headers=ADMIN).json()
    assert [v["version"] for v in rep["versions"]] == [1, 2]
    assert rep["versions"][1]["arms"] == ["A", "B", "C", "D"] and len(rep["versions"][1]["days"][0]["arm_shares"]) == 4
    assert [a["name"] for a in rep["arms"]] == ["A", "B", "C", "D"]
