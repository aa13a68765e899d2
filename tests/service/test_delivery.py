"""Delivery reports (POST /players/{pid}/decisions/{id}/delivery) and the experiment's
``undelivered`` rule, through the API on SQLite and PostgreSQL: first answer wins, the report,
export and history show them, and ``ignore`` folds an undelivered decision's reward as unobserved."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import pytest

from app.bandit import BanditConfig, Policy, player_key
from tests.service.conftest import ADMIN, Api, assert_problem

START = dt.date(2024, 6, 1)
CONFIG = {"strategy": {"kind": "egreedy", "epsilon": 0.2}, "oracle": {"kind": "mean"}, "forced_pulls": 1}


def _delivery(api: Api, key: dict[str, str], player: str, decision_id: str, **body: Any) -> Any:
    return api.c.post(f"/players/{player}/decisions/{decision_id}/delivery", json=body, headers=key)


def _day(api: Api, key: dict[str, str], player: str, day: int) -> dict[str, Any]:
    r = api.next_arm(key, player, (START + dt.timedelta(days=day - 1)).isoformat())
    assert r.status_code == 201, r.text
    return r.json()  # type: ignore[no-any-return]


def test_first_answer_wins_and_replace_overwrites(api: Api) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    d = _day(api, key, "p1", 1)
    at = "2024-06-01T08:30:00+02:00"
    r = _delivery(api, key, "p1", d["decision_id"], delivered=False, at=at)
    assert r.status_code == 201 and r.json() == {"decision_id": d["decision_id"], "delivered": False,
                                                 "delivered_at": "2024-06-01T06:30:00Z", "status": "stored"}
    again = _delivery(api, key, "p1", d["decision_id"], delivered=False)  # a retry without at: the first kept
    assert again.status_code == 200 and again.json()["status"] == "unchanged"
    assert again.json()["delivered_at"] == "2024-06-01T06:30:00Z"
    problem = assert_problem(_delivery(api, key, "p1", d["decision_id"], delivered=True), 409, "delivery_conflict")
    assert problem["stored_delivered"] is False
    r = _delivery(api, key, "p1", d["decision_id"], delivered=True, replace=True, at="2024-06-01T09:00:00Z")
    assert r.status_code == 200 and r.json()["status"] == "replaced" and r.json()["delivered"] is True
    (item,) = api.c.get("/players/p1/history", headers=key).json()["items"]
    assert item["delivered"] is True and item["delivered_at"] == "2024-06-01T09:00:00Z"


def test_bad_or_foreign_reports_change_nothing(api: Api) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    _, other_key = api.experiment_with_key(**CONFIG)
    d = _day(api, key, "p1", 1)
    _day(api, key, "p2", 1)
    assert_problem(_delivery(api, key, "p2", d["decision_id"], delivered=True), 404, "decision_not_found")
    assert_problem(_delivery(api, other_key, "p1", d["decision_id"], delivered=True), 404, "decision_not_found")
    assert_problem(_delivery(api, key, "p1", "dec_unknown", delivered=True), 404, "decision_not_found")
    for body in ({"delivered": "yes"}, {"delivered": 1}, {}, {"delivered": True, "at": "2024-06-01T08:00:00"},
                 {"delivered": True, "extra": 1}):
        assert_problem(_delivery(api, key, "p1", d["decision_id"], **body), 422, "validation_error")
    (item,) = api.c.get("/players/p1/history", headers=key).json()["items"]
    assert item["delivered"] is None and item["delivered_at"] is None


@pytest.mark.parametrize("undelivered", ["learn", "ignore"])
def test_the_undelivered_rule_decides_what_is_learnt(api: Api, undelivered: str) -> None:
    exp_id, key = api.experiment_with_key(seed=5, undelivered=undelivered, **CONFIG)
    assert api.c.get(f"/experiments/{exp_id}", headers=ADMIN).json()["undelivered"] == undelivered
    made = []
    for day in range(1, 21):
        d = _day(api, key, "p1", day)
        made.append(d)
        steps = 9000 if day % 3 == 0 else 1000 + 100 * d["arm"]["index"]
        assert api.reward(key, "p1", d["decision_id"], steps).status_code == 201
        if day % 3 == 0:  # the big rewards were never delivered
            assert _delivery(api, key, "p1", d["decision_id"], delivered=False).status_code == 201
        elif day % 2 == 0:
            assert _delivery(api, key, "p1", d["decision_id"], delivered=True).status_code == 201
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **CONFIG))
    differs = 0
    for t in range(1, 20):
        arms = [h["arm"]["index"] for h in history[:t]]
        steps = [float(h["steps"]) for h in history[:t]]
        ignored = [undelivered == "ignore" and h["delivered"] is False for h in history[:t]]
        u = policy.draws_one(player_key(5, "p1"), t + 1)
        want = policy.decide_one(policy.fold_one(arms, steps, [not i for i in ignored]), t + 1, *u)
        assert (made[t]["arm"]["index"], tuple(made[t]["probabilities"])) == (want.arm, want.probabilities)
        learnt = policy.decide_one(policy.fold_one(arms, steps, [True] * t), t + 1, *u)
        differs += learnt.probabilities != want.probabilities
    assert (differs > 0) == (undelivered == "ignore")


def test_the_rule_is_versioned_and_validated(api: Api) -> None:
    exp_id, _ = api.experiment_with_key(**CONFIG)
    assert api.c.get(f"/experiments/{exp_id}", headers=ADMIN).json()["undelivered"] == "learn"
    r = api.c.patch(f"/experiments/{exp_id}", json={"undelivered": "ignore"}, headers=ADMIN)
    assert r.status_code == 200 and r.json()["version"] == 2 and r.json()["undelivered"] == "ignore"
    assert api.c.get(f"/experiments/{exp_id}/versions/1", headers=ADMIN).json()["undelivered"] == "learn"
    assert_problem(api.c.patch(f"/experiments/{exp_id}", json={"undelivered": "drop"}, headers=ADMIN), 422,
                   "validation_error")


def test_report_and_export_show_delivery_by_arm_and_day(api: Api) -> None:
    exp_id, key = api.experiment_with_key(**CONFIG)
    answers: dict[tuple[int, int], list[bool]] = {}  # (day, arm) -> the reports
    decisions = []
    for p in ("p1", "p2", "p3", "p4"):
        for day in range(1, 6):
            d = _day(api, key, p, day)
            decisions.append(d)
            if (day + len(p)) % 4:  # some decisions never reported
                delivered = (day * int(p[1])) % 3 != 0
                assert _delivery(api, key, p, d["decision_id"], delivered=delivered).status_code == 201
                answers.setdefault((day, d["arm"]["index"]), []).append(delivered)
    report = api.c.get(f"/experiments/{exp_id}/report", headers=ADMIN).json()
    for d in report["versions"][0]["days"]:
        day_answers = [a for (day, _), v in answers.items() if day == d["day"] for a in v]
        assert d["delivery_reports"] == len(day_answers) and d["delivered"] == sum(day_answers)
        for arm, rate in enumerate(d["arm_delivery_rates"]):
            v = answers.get((d["day"], arm), [])
            assert rate == (sum(v) / len(v) if v else None)
    for a in report["arms"]:
        v = [x for (_, arm), xs in answers.items() if arm == a["index"] for x in xs]
        assert (a["delivery_reports"], a["delivered"]) == (len(v), sum(v))
        assert a["delivery_rate"] == (sum(v) / len(v) if v else None)
    lines = api.c.get(f"/experiments/{exp_id}/export", params={"format": "jsonl"}, headers=ADMIN).text.splitlines()
    exported = [json.loads(line) for line in lines]
    assert sum(e["delivered"] is not None for e in exported) == sum(len(v) for v in answers.values())
    assert sum(e["delivered"] is True for e in exported) == sum(sum(v) for v in answers.values())
    assert all((e["delivered"] is None) == (e["delivered_at"] is None) for e in exported)


def test_evaluation_folds_histories_by_the_experiments_rule(api: Api) -> None:
    """Under "ignore" the logging config on its own log has every weight 1 only if the candidates'
    histories leave the undelivered rewards out, as the decisions did."""
    exp_id, key = api.experiment_with_key(seed=2, undelivered="ignore", min_propensity=0.05, **CONFIG)
    for p in ("p1", "p2", "p3"):
        for day in range(1, 16):
            d = _day(api, key, p, day)
            assert api.reward(key, p, d["decision_id"], 1000 + 900 * d["arm"]["index"] + 50 * day).status_code == 201
            if day % 2:
                assert _delivery(api, key, p, d["decision_id"], delivered=day % 4 == 1).status_code == 201
    body = {"candidates": [{"name": "logging", "min_propensity": 0.05, **CONFIG}]}
    out = api.c.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN).json()
    (logging,) = out["candidates"]
    assert out["decisions"] == 45 and logging["ess"] == pytest.approx(45)
    assert logging["ips"]["estimate"] == pytest.approx(out["logged"]["mean_steps"])
