"""Evaluate and report with context features, on SQLite and PostgreSQL: a contextual candidate is
computed at each logged decision in that decision's stored context (checked against the core's
single-player path on the history endpoint's contexts), read under the candidate's own features;
the report's per-level counts, arm mix and means equal the history's."""

from __future__ import annotations

import datetime as dt
import math
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.bandit import BanditConfig, Policy
from tests.service.conftest import ADMIN, Api, assert_problem

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]
ARM_VALUES = (-0.2, -0.1, 0.0)
FEATURES = [
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "temp", "kind": "numeric", "low": -20.0, "high": 44.0, "missing": 15.0},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
]
ORACLE = {"kind": "regression", "lags": 0, "ridge": 0.01, "context": FEATURES, "arm_effects": "indicator",
          "interactions": ["weekend"]}
LOGGING = {"strategy": {"kind": "egreedy", "epsilon": 0.3}, "oracle": ORACLE, "forced_pulls": 1,
           "min_propensity": 0.05}
START = dt.date(2026, 3, 2)
PLAYERS, DAYS = 5, 12


def _context(p: int, day: int) -> dict[str, Any] | None:
    if (p + day) % 6 == 0:
        return None  # none sent
    ctx: dict[str, Any] = {"weekend": (p + day) % 3 == 0, "temp": [-20.0, 3.5, None, 20.0, 44.0][(p + 2 * day) % 5]}
    if (p + day) % 4:
        ctx["weather"] = ["sun", "rain", "snow"][(p + day) % 3]
    return ctx


def _steps(p: int, day: int, arm: int, ctx: dict[str, Any] | None) -> int:
    weekend = bool(ctx and ctx.get("weekend"))
    return 3000 + 90 * p + 13 * day + (2000 if (arm == 1) == weekend else 0) + 300 * arm


def _replay(api: Api) -> tuple[int, dict[str, str]]:
    exp_id, key = api.experiment_with_key(arms=ARMS, seed=3, **LOGGING)
    for day in range(1, DAYS + 1):
        for p in range(PLAYERS):
            body: dict[str, Any] = {"date": (START + dt.timedelta(days=day - 1)).isoformat()}
            ctx = _context(p, day)
            if ctx is not None:
                body["context"] = ctx
            r = api.c.post(f"/players/p{p}/next-arm", json=body, headers=key)
            assert r.status_code == 201, r.text
            if (p + 3 * day) % 5:
                d = r.json()
                steps = _steps(p, day, d["arm"]["index"], ctx)
                assert api.reward(key, f"p{p}", d["decision_id"], steps).status_code == 201
    return exp_id, key


@pytest.fixture
def study(api: Api, client: TestClient) -> tuple[int, dict[str, list[dict[str, Any]]]]:
    exp_id, key = _replay(api)
    history = {f"p{p}": client.get(f"/players/p{p}/history", params={"limit": 500}, headers=key).json()["items"]
               for p in range(PLAYERS)}
    return exp_id, history


def _independent_ips(history: dict[str, list[dict[str, Any]]], target: BanditConfig) -> tuple[float, float, float]:
    """(IPS, sum of weights, logged mean) with the core's single-player path, each decision in its
    context as the history endpoint answers it, read under the target's features."""
    policy = Policy(target)
    terms, weights, rewards = [], [], []
    for items in history.values():
        contexts = [policy.encode_context(x["context"], strict=False) for x in items]
        for j, d in enumerate(items):
            if d["steps"] is None:
                continue
            before = items[:j]
            state = policy.fold_one([x["arm"]["index"] for x in before],
                                    [0.0 if x["steps"] is None else float(x["steps"]) for x in before],
                                    [x["steps"] is not None for x in before], contexts[:j])
            pi = policy.decide_one(state, d["day"], 0.5, 0.5, [0.5] * policy.n_arms, context=contexts[j]).probabilities
            w = pi[d["arm"]["index"]] / d["propensity"]
            terms.append(w * d["steps"])
            weights.append(w)
            rewards.append(d["steps"])
    return sum(terms) / len(terms), sum(weights), sum(rewards) / len(rewards)


def test_a_contextual_candidate_is_evaluated_in_each_decisions_context(client: TestClient, study: Any) -> None:
    exp_id, history = study
    own_features = [FEATURES[0], {"name": "weather", "kind": "categorical", "levels": ["sun", "rain"]}]
    candidates = [
        {"name": "logging", **LOGGING},
        # differs by context: no interaction, so the arm effects do not move with the weekend
        {"name": "no-interaction", **LOGGING, "oracle": {**ORACLE, "interactions": []}},
        # its own features: temp is not one (ignored), "snow" is not a level of its weather (missing)
        {"name": "own-features", **LOGGING, "strategy": {"kind": "ucbt"},
         "oracle": {**ORACLE, "context": own_features}},
        {"name": "no-context", **LOGGING, "oracle": {"kind": "regression", "lags": 0, "ridge": 0.01}},
    ]
    r = client.post(f"/experiments/{exp_id}/evaluate", json={"candidates": candidates}, headers=ADMIN)
    assert r.status_code == 200, r.text
    out = r.json()
    rewarded = sum(d["steps"] is not None for items in history.values() for d in items)
    assert out["decisions"] == rewarded and out["players"] == PLAYERS
    got = {c["name"]: c for c in out["candidates"]}
    # the logging policy on its own log: every weight is 1, IPS is the logged mean
    logging = got["logging"]
    assert logging["ess"] == pytest.approx(rewarded) and logging["ips"]["estimate"] == pytest.approx(
        out["logged"]["mean_steps"])
    # DR adds cross-fitted control variates (model term, weight term): not the logged mean by definition
    assert logging["dr"]["ci95"][0] < logging["dr"]["estimate"] < logging["dr"]["ci95"][1]
    estimates = set()
    for c in candidates:
        config = BanditConfig(arm_values=ARM_VALUES, **{k: v for k, v in c.items() if k != "name"})
        ips, weight, logged = _independent_ips(history, config)
        e = got[c["name"]]
        assert e["unsupported_share"] == 0
        assert e["ips"]["estimate"] == pytest.approx(ips, rel=1e-9)
        assert e["snips"]["estimate"] == pytest.approx(ips * rewarded / weight, rel=1e-9)
        assert out["logged"]["mean_steps"] == pytest.approx(logged)
        estimates.add(round(e["ips"]["estimate"], 6))
    assert len(estimates) == len(candidates)  # the context changes what each candidate would have done


def test_a_candidate_the_core_refuses_is_a_validation_problem(api: Api) -> None:
    exp_id, _ = api.experiment_with_key(arms=ARMS, **LOGGING)
    bad = {**LOGGING, "oracle": {**ORACLE, "interactions": ["wind"]}}
    r = api.c.post(f"/experiments/{exp_id}/evaluate", json={"candidates": [{"name": "bad", **bad}]}, headers=ADMIN)
    assert_problem(r, 422, "validation_error")


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _level(feature: dict[str, Any], ctx: dict[str, Any] | None) -> str:
    v = (ctx or {}).get(feature["name"])
    if v is None:
        return "missing"
    if feature["kind"] == "binary":
        return "true" if v else "false"
    if feature["kind"] == "categorical":
        return str(v)
    return ["[-20, -4)", "[-4, 12)", "[12, 28)", "[28, 44]"][min(int((v + 20) // 16), 3)]


def test_the_report_shows_each_context_level(client: TestClient, study: Any) -> None:
    exp_id, history = study
    r = client.get(f"/experiments/{exp_id}/report", headers=ADMIN)
    assert r.status_code == 200, r.text
    report = r.json()
    decisions = [d for items in history.values() for d in items]
    assert [f["name"] for f in report["context"]] == ["weekend", "temp", "weather"]
    expected_levels = {"weekend": ["true", "false", "missing"],
                       "temp": ["[-20, -4)", "[-4, 12)", "[12, 28)", "[28, 44]", "missing"],
                       "weather": ["sun", "rain", "snow", "missing"]}
    for feature, shown in zip(FEATURES, report["context"], strict=True):
        assert shown["kind"] == feature["kind"]
        assert [lv["level"] for lv in shown["levels"]] == expected_levels[feature["name"]]
        assert sum(lv["decisions"] for lv in shown["levels"]) == len(decisions)
        for lv in shown["levels"]:
            mine = [d for d in decisions if _level(feature, d["context"]) == lv["level"]]
            steps = [float(d["steps"]) for d in mine if d["steps"] is not None]
            assert (lv["decisions"], lv["rewards"]) == (len(mine), len(steps))
            assert lv["mean_steps"] == pytest.approx(_mean(steps))
            if len(steps) > 1:
                mean = sum(steps) / len(steps)
                sd = math.sqrt(sum((s - mean) ** 2 for s in steps) / (len(steps) - 1))
                assert lv["se"] == pytest.approx(sd / math.sqrt(len(steps)))
            for a in range(3):
                of_arm = [d for d in mine if d["arm"]["index"] == a]
                share = len(of_arm) / len(mine) if mine else 0.0
                assert lv["arm_shares"][a] == pytest.approx(share)
                arm_steps = [float(d["steps"]) for d in of_arm if d["steps"] is not None]
                assert lv["arm_mean_steps"][a] == pytest.approx(_mean(arm_steps))
    # every level this log can produce is met (the test would not see a mis-binned value otherwise)
    assert all(lv["decisions"] > 0 for f in report["context"] for lv in f["levels"])


def test_an_experiment_without_features_reports_no_context_and_evaluates_contextual_candidates(
        api: Api, client: TestClient) -> None:
    exp_id, key = api.experiment_with_key(arms=ARMS, strategy={"kind": "ucbt"}, min_propensity=0.05)
    for day in range(6):
        for p in ("p", "q"):
            d = api.next_arm(key, p, (START + dt.timedelta(days=day)).isoformat()).json()
            assert api.reward(key, p, d["decision_id"], 3000 + 500 * d["arm"]["index"] + day).status_code == 201
    assert client.get(f"/experiments/{exp_id}/report", headers=ADMIN).json()["context"] == []
    # no decision has a stored context: a contextual candidate reads every feature as missing
    history = {p: client.get(f"/players/{p}/history", headers=key).json()["items"] for p in ("p", "q")}
    r = client.post(f"/experiments/{exp_id}/evaluate", json={"candidates": [{"name": "ctx", **LOGGING}]},
                    headers=ADMIN)
    assert r.status_code == 200, r.text
    config = BanditConfig(arm_values=ARM_VALUES, **LOGGING)
    assert r.json()["candidates"][0]["ips"]["estimate"] == pytest.approx(_independent_ips(history, config)[0],
                                                                         rel=1e-9)


def test_the_evaluations_context_grid_is_next_arms_reading_of_each_stored_context() -> None:
    """``context_grid`` (feature by feature, each distinct value once) equals ``stored_columns``
    (next-arm's reader) on every stored text, the ones the features do not accept included."""
    import json

    import numpy as np

    from app.services.context import context_grid, stored_columns

    indicator_temp = {**FEATURES[1], "missing": "indicator"}
    for features in (FEATURES, [FEATURES[0], indicator_temp, {**FEATURES[2], "levels": ["sun", "rain"]}]):
        policy = Policy(BanditConfig(arm_values=ARM_VALUES, **{**LOGGING, "oracle": {**ORACLE, "context": features}}))
        stored = [{"weekend": True, "temp": 3.5, "weather": "snow"}, {"weekend": 1, "temp": True}, {"temp": 1},
                  {"temp": 1.0, "weather": ["sun"]}, {"temp": 99.0, "wind": 3}, {"weekend": False, "temp": "warm"},
                  {}, {"weather": "rain", "weekend": None}, {"temp": -20, "weather": "sun"}]
        texts: list[str | None] = [json.dumps(v, sort_keys=True) for v in stored] + [None]
        texts = texts + texts[::-1]
        row, col = np.zeros(len(texts), np.int64), np.arange(len(texts), dtype=np.int64)
        grid = context_grid(policy, texts, row, col, (1, len(texts) + 2))
        for j, text in enumerate(texts):
            assert grid[0, j].tolist() == stored_columns(policy, text), text
        assert grid[0, -1].tolist() == policy.encode_context(None)  # a position without a decision
