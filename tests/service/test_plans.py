"""Offline plans (POST /players/{pid}/plan) and recording their decisions (next-arm with plan_id),
through the API on SQLite and PostgreSQL: a plan is the core's on the player's log, reproducible,
respects the available arms; recording is idempotent, in date order, scoped to the player."""

from __future__ import annotations

import datetime as dt
from typing import Any

from app.bandit import BanditConfig, Policy, player_key
from app.bandit.plans import plan_one
from tests.service.conftest import ADMIN, Api, assert_problem

START = dt.date(2024, 6, 1)
CONFIG = {"strategy": {"kind": "egreedy", "epsilon": 0.2}, "oracle": {"kind": "mean"}, "forced_pulls": 1,
          "min_propensity": 0.05}


def _date(day: int) -> str:
    return (START + dt.timedelta(days=day - 1)).isoformat()


def _plan(api: Api, key: dict[str, str], player: str, start: int, days: int, **extra: Any) -> Any:
    return api.c.post(f"/players/{player}/plan", json={"start_date": _date(start), "days": days, **extra},
                      headers=key)


def _next(api: Api, key: dict[str, str], player: str, day: int, **extra: Any) -> Any:
    return api.c.post(f"/players/{player}/next-arm", json={"date": _date(day), **extra}, headers=key)


def _live_days(api: Api, key: dict[str, str], player: str, days: int) -> None:
    for day in range(1, days + 1):
        d = _next(api, key, player, day).json()
        if day % 3:
            assert api.reward(key, player, d["decision_id"], 1000 + 800 * d["arm"]["index"] + 37 * day).status_code == 201


def test_a_plan_is_the_cores_on_the_log_and_reproducible(api: Api) -> None:
    _, key = api.experiment_with_key(seed=4, **CONFIG)
    _live_days(api, key, "p1", 9)
    r = _plan(api, key, "p1", 10, 5)
    assert r.status_code == 201, r.text
    plan = r.json()
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    steps = [h["steps"] for h in history]
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **CONFIG))
    want = plan_one(policy, [h["arm"]["index"] for h in history], [0.0 if s is None else float(s) for s in steps],
                    [s is not None for s in steps], 10, 5, player_key(4, "p1"))
    assert plan["basis_decisions"] == 9 and plan["basis_rewards"] == 6 and plan["config_version"] == 1
    assert [i["date"] for i in plan["items"]] == [_date(d) for d in range(10, 15)]
    assert [(i["day"], i["arm"]["index"], tuple(i["probabilities"]), i["reason"], i["forced"]) for i in plan["items"]] == [
        (10 + j, d.arm, d.probabilities, d.reason, d.forced) for j, d in enumerate(want)]
    again = _plan(api, key, "p1", 10, 5).json()
    assert again["plan_id"] != plan["plan_id"] and again["items"] == plan["items"]


def test_recording_a_plan_is_idempotent_and_in_date_order(api: Api) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    _live_days(api, key, "p1", 4)
    plan = _plan(api, key, "p1", 5, 4).json()
    pid = plan["plan_id"]
    first = _next(api, key, "p1", 5, plan_id=pid)
    assert first.status_code == 201, first.text
    d = first.json()
    entry = plan["items"][0]
    assert (d["reason"], d["plan_id"], d["arm"], d["probabilities"], d["day"]) == (
        "plan", pid, entry["arm"], entry["probabilities"], 5)
    assert d["propensity"] == entry["probabilities"][entry["arm"]["index"]]
    retry = _next(api, key, "p1", 5, plan_id=pid)
    assert retry.status_code == 200 and retry.json() == d
    assert _next(api, key, "p1", 5).json() == d  # a live retry of the date answers it too
    # Day 7 from the plan (the player did not play on day 6): the plan's entry for that date.
    seventh = _next(api, key, "p1", 7, plan_id=pid).json()
    assert seventh["arm"] == plan["items"][2]["arm"] and seventh["day"] == 6
    assert_problem(_next(api, key, "p1", 6, plan_id=pid), 409, "date_before_latest")
    live = _next(api, key, "p1", 8).json()  # back online: a live decision
    problem = assert_problem(_next(api, key, "p1", 8, plan_id=pid), 409, "date_decided")
    assert problem["decision"] == live
    assert_problem(_next(api, key, "p1", 9, plan_id=pid), 422, "date_not_in_plan")
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    assert [h["plan_id"] for h in history] == [None] * 4 + [pid, pid, None]


def test_plans_are_scoped_to_their_player_and_experiment(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    _, other = api.experiment_with_key(**CONFIG)
    pid = _plan(api, key, "p1", 1, 3).json()["plan_id"]
    assert_problem(_next(api, key, "p2", 1, plan_id=pid), 404, "plan_not_found")
    assert_problem(_next(api, other, "p1", 1, plan_id=pid), 404, "plan_not_found")
    assert_problem(_next(api, key, "p1", 1, plan_id="plan_unknown"), 404, "plan_not_found")
    assert_problem(_next(api, key, "p1", 1, plan_id=pid, available_arms=["A"]), 422, "plan_with_available_arms")
    assert api.c.get("/players/p1/history", headers=key).json()["items"] == []
    assert_problem(api.c.get("/players/p2", headers=key), 404, "player_not_found")


def test_bad_plan_requests_write_nothing(api: Api) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    for days in (0, 15, "3", 2.0):
        assert_problem(_plan(api, key, "p1", 1, days), 422, "validation_error")  # type: ignore[arg-type]
    assert_problem(_plan(api, key, "p1", 1, 3, available_arms=["Z"]), 422, "unknown_arm")
    assert_problem(api.c.post("/players/p1/plan", json={"days": 3}, headers=key), 422, "validation_error")
    assert_problem(api.c.get("/players/p1", headers=key), 404, "player_not_found")
    _live_days(api, key, "p1", 3)
    assert_problem(_plan(api, key, "p1", 3, 2), 409, "date_before_latest")


def test_a_plan_respects_the_available_arms(api: Api) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    _live_days(api, key, "p1", 6)
    plan = _plan(api, key, "p1", 7, 6, available_arms=["C", "A"]).json()
    assert plan["available_arms"] == ["A", "C"]
    for item in plan["items"]:
        assert item["arm"]["name"] in ("A", "C") and item["probabilities"][1] == 0.0
        assert item["reason"].endswith(":avail")
    d = _next(api, key, "p1", 7, plan_id=plan["plan_id"]).json()
    assert d["available_arms"] == ["A", "C"] and d["reason"] == "plan"


def test_a_planned_decision_is_exported_and_evaluated_on_its_basis(api: Api) -> None:
    """The logging config evaluated on its own log has every weight 1 only if a planned decision's
    distribution is computed from the history the plan saw (not the log before the decision)."""
    config = {"strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"}, "forced_pulls": 1}
    exp_id, key = api.experiment_with_key(seed=9, **config)  # every reward moves its distribution
    for p in ("p1", "p2", "p3"):
        _live_days(api, key, p, 6)
        plan = _plan(api, key, p, 7, 5).json()
        for day in (7, 8, 10):
            d = _next(api, key, p, day, plan_id=plan["plan_id"]).json()
            assert api.reward(key, p, d["decision_id"], 2000 + 500 * d["arm"]["index"]).status_code == 201
        for day in (11, 12, 13):
            d = _next(api, key, p, day).json()
            assert api.reward(key, p, d["decision_id"], 2000 + 500 * d["arm"]["index"]).status_code == 201
    lines = api.c.get(f"/experiments/{exp_id}/export", params={"format": "jsonl"}, headers=ADMIN).text.splitlines()
    assert sum('"reason":"plan"' in line for line in lines) == 9
    body = {"candidates": [{"name": "logging", **config}]}
    out = api.c.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN).json()
    (logging,) = out["candidates"]
    assert abs(logging["ess"] - out["decisions"]) < 1e-9 and out["decisions"] == 3 * (4 + 6)
    assert abs(logging["ips"]["estimate"] - out["logged"]["mean_steps"]) < 1e-6


def test_erasing_the_player_erases_their_plans(api: Api, db_url: str) -> None:
    from sqlalchemy import create_engine, text

    _, key = api.experiment_with_key(**CONFIG)
    pid = _plan(api, key, "p1", 1, 3).json()["plan_id"]
    assert _next(api, key, "p1", 1, plan_id=pid).status_code == 201
    assert api.c.delete("/players/p1", headers=key).status_code == 204
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM plans")).scalar_one() == 0
    finally:
        engine.dispose()
    assert_problem(_next(api, key, "p1", 2, plan_id=pid), 404, "plan_not_found")
