"""Offline plans with context features, on SQLite and PostgreSQL: each planned date is decided in
the context given for it in advance (the core's ``plan_one`` on the log's stored contexts), the
recorded decision keeps that context, a context the features do not accept writes nothing, and
the evaluation recomputes a planned decision from its plan's basis and contexts."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import create_engine, text

from app.bandit import BanditConfig, Policy, player_key
from app.bandit.plans import plan_one
from tests.service.conftest import ADMIN, Api, assert_problem

START = dt.date(2024, 6, 1)
FEATURES = [
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
]
ORACLE = {"kind": "regression", "lags": 1, "ridge": 0.01, "context": FEATURES, "arm_effects": "indicator",
          "interactions": ["weekend"]}
CONFIG = {"strategy": {"kind": "egreedy", "epsilon": 0.2}, "oracle": ORACLE, "forced_pulls": 1,
          "min_propensity": 0.05}


def _date(day: int) -> str:
    return (START + dt.timedelta(days=day - 1)).isoformat()


def _context(day: int) -> dict[str, Any] | None:
    if day % 5 == 0:
        return None
    return {"weekend": day % 3 == 0, **({"weather": ["sun", "rain", "snow"][day % 3]} if day % 2 else {})}


def _next(api: Api, key: dict[str, str], player: str, day: int, **extra: Any) -> Any:
    return api.c.post(f"/players/{player}/next-arm", json={"date": _date(day), **extra}, headers=key)


def _live_days(api: Api, key: dict[str, str], player: str, first: int, last: int) -> None:
    for day in range(first, last + 1):
        ctx = _context(day)
        d = _next(api, key, player, day, **({} if ctx is None else {"context": ctx})).json()
        if day % 4:
            steps = 2000 + (1500 if (d["arm"]["index"] == 1) == bool(ctx and ctx["weekend"]) else 0) + 23 * day
            assert api.reward(key, player, d["decision_id"], steps).status_code == 201


def _plan(api: Api, key: dict[str, str], player: str, start: int, days: int, **extra: Any) -> Any:
    return api.c.post(f"/players/{player}/plan", json={"start_date": _date(start), "days": days, **extra},
                      headers=key)


def test_a_plan_decides_each_date_in_its_context(api: Api) -> None:
    _, key = api.experiment_with_key(seed=6, **CONFIG)
    _live_days(api, key, "p1", 1, 24)
    ahead = {_date(25): {"weekend": True, "weather": "rain"}, _date(27): {"weekend": False, "weather": None},
             _date(28): {}}
    r = _plan(api, key, "p1", 25, 5, contexts=ahead)
    assert r.status_code == 201, r.text
    plan = r.json()
    assert [i["context"] for i in plan["items"]] == [{"weekend": True, "weather": "rain"}, None, {"weekend": False},
                                                     {}, None]
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **CONFIG))
    steps = [h["steps"] for h in history]
    want = plan_one(policy, [h["arm"]["index"] for h in history], [0.0 if s is None else float(s) for s in steps],
                    [s is not None for s in steps], 25, 5, player_key(6, "p1"),
                    context=[policy.encode_context(h["context"]) for h in history],
                    plan_context=[policy.encode_context(i["context"]) for i in plan["items"]])
    assert [(i["arm"]["index"], tuple(i["probabilities"]), i["reason"]) for i in plan["items"]] == [
        (d.arm, d.probabilities, d.reason) for d in want]
    # the context changes the plan: the same plan with every date's context missing differs
    blank = plan_one(policy, [h["arm"]["index"] for h in history], [0.0 if s is None else float(s) for s in steps],
                     [s is not None for s in steps], 25, 5, player_key(6, "p1"),
                     context=[policy.encode_context(h["context"]) for h in history],
                     plan_context=[policy.encode_context(None)] * 5)
    assert [d.probabilities for d in blank] != [d.probabilities for d in want]
    pid = plan["plan_id"]
    first = _next(api, key, "p1", 25, plan_id=pid)
    assert first.status_code == 201, first.text
    assert first.json()["context"] == {"weekend": True, "weather": "rain"} and first.json()["reason"] == "plan"
    # a context sent with plan_id: accepted only if it is the plan's for the date
    same = _next(api, key, "p1", 27, plan_id=pid, context={"weekend": False, "weather": None})
    assert same.status_code == 201 and same.json()["context"] == {"weekend": False}
    assert_problem(_next(api, key, "p1", 28, plan_id=pid, context={"weekend": True}), 422, "plan_with_context")
    assert _next(api, key, "p1", 29, plan_id=pid, context={}).json()["context"] is None  # none given: none sent
    stored = [h["context"] for h in api.c.get("/players/p1/history", headers=key).json()["items"]][24:]
    assert stored == [{"weekend": True, "weather": "rain"}, {"weekend": False}, None]


def test_a_plan_context_the_features_do_not_accept_writes_nothing(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    for ctx, feature, reason in [({"wind": 2}, "wind", "unknown"), ({"weekend": 1}, "weekend", "type"),
                                 ({"weather": "fog"}, "weather", "range")]:
        problem = assert_problem(_plan(api, key, "p1", 1, 3, contexts={_date(2): ctx}), 422, "invalid_context")
        assert (problem["feature"], problem["reason"], problem["date"]) == (feature, reason, _date(2))
    problem = assert_problem(_plan(api, key, "p1", 1, 3, contexts={_date(4): {}}), 422, "context_date_not_in_plan")
    assert problem["dates"] == [_date(4)]
    assert_problem(_plan(api, key, "p1", 1, 3, contexts={"2024-13-01": {}}), 422, "validation_error")
    assert_problem(api.c.get("/players/p1", headers=key), 404, "player_not_found")
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM plans")).scalar_one() == 0
    finally:
        engine.dispose()
    # an experiment without features: a plan without contexts as before, any feature unknown
    _, plain = api.experiment_with_key(strategy={"kind": "ucbt"})
    assert _plan(api, plain, "q", 1, 2).status_code == 201
    assert_problem(_plan(api, plain, "q2", 1, 2, contexts={_date(1): {"weekend": True}}), 422, "invalid_context")


def test_a_planned_decision_in_context_is_evaluated_on_its_basis(api: Api) -> None:
    """The logging config on its own log has every weight 1 only if each planned decision is
    recomputed from its plan's basis, the basis' stored contexts and the planned dates' contexts."""
    exp_id, key = api.experiment_with_key(seed=9, **CONFIG)
    for p in ("p1", "p2", "p3"):
        _live_days(api, key, p, 1, 6)
        plan = _plan(api, key, p, 7, 5, contexts={_date(d): _context(d) or {} for d in range(7, 12)}).json()
        for day in (7, 8, 10):
            d = _next(api, key, p, day, plan_id=plan["plan_id"]).json()
            assert api.reward(key, p, d["decision_id"], 2000 + 500 * d["arm"]["index"]).status_code == 201
        _live_days(api, key, p, 11, 14)
    body = {"candidates": [{"name": "logging", **CONFIG}]}
    out = api.c.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN).json()
    (logging,) = out["candidates"]
    assert out["decisions"] == 3 * (5 + 3 + 3)
    assert abs(logging["ess"] - out["decisions"]) < 1e-9
    assert abs(logging["ips"]["estimate"] - out["logged"]["mean_steps"]) < 1e-6
