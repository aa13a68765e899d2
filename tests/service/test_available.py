"""Unavailable arms (next-arm's ``available_arms``) and the fallback decision, through the API on
SQLite and PostgreSQL: decisions among the available arms equal the core's, the set is stored,
answered and exported, evaluation computes candidates on it, bad sets write nothing, and a
decision the policy cannot compute answers the fallback instead of a 500."""

from __future__ import annotations

import csv
import datetime as dt
import io
import json
import math
from typing import Any

from sqlalchemy import create_engine, text

from app.bandit import BanditConfig, Policy, player_key
from app.bandit.policy import RESTRICTED_SUFFIX
from tests.service.conftest import ADMIN, Api, assert_problem

START = dt.date(2024, 6, 1)
NAMES = ("A", "B", "C")
CONFIG = {"strategy": {"kind": "egreedy", "epsilon": 0.2}, "oracle": {"kind": "mean"}, "forced_pulls": 1,
          "min_propensity": 0.05}
# Day t's available arms (None: the field left out): every pattern, some days all arms named.
PATTERNS = [None, ["A", "C"], ["B"], ["C", "A", "C"], ["A", "B", "C"], ["B", "C"], None, ["A"]]


def _date(day: int) -> str:
    return (START + dt.timedelta(days=day - 1)).isoformat()


def _next(api: Api, key: dict[str, str], player: str, day: int, available: list[str] | None) -> Any:
    body: dict[str, Any] = {"date": _date(day)}
    if available is not None:
        body["available_arms"] = available
    return api.c.post(f"/players/{player}/next-arm", json=body, headers=key)


def _play(api: Api, key: dict[str, str], player: str, days: int) -> list[dict[str, Any]]:
    out = []
    for day in range(1, days + 1):
        r = _next(api, key, player, day, PATTERNS[day % len(PATTERNS)])
        assert r.status_code == 201, r.text
        d = r.json()
        if day % 4:
            assert api.reward(key, player, d["decision_id"], 1000 + 700 * d["arm"]["index"] + 13 * day).status_code == 201
        out.append(d)
    return out


def test_decisions_among_the_available_arms_are_the_cores(api: Api) -> None:
    _, key = api.experiment_with_key(seed=7, **CONFIG)
    made = _play(api, key, "p1", 24)
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **CONFIG))
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    for t, (d, h) in enumerate(zip(made, history, strict=True)):
        pattern = PATTERNS[(t + 1) % len(PATTERNS)]
        chosen = None if pattern is None or set(pattern) == set(NAMES) else sorted(set(pattern))
        assert d["available_arms"] == chosen and h["available_arms"] == chosen
        mask = None if chosen is None else [n in chosen for n in NAMES]
        arms = [x["arm"]["index"] for x in history[:t]]
        steps = [x["steps"] for x in history[:t]]
        state = policy.fold_one(arms, [0.0 if s is None else float(s) for s in steps], [s is not None for s in steps])
        want = policy.decide_one(state, t + 1, *policy.draws_one(player_key(7, "p1"), t + 1), available=mask)
        assert (d["arm"]["index"], tuple(d["probabilities"]), d["reason"]) == (
            want.arm, want.probabilities, want.reason)
        if chosen is not None:
            assert d["reason"].endswith(RESTRICTED_SUFFIX) and d["arm"]["name"] in chosen
            assert all(p == 0.0 for n, p in zip(NAMES, d["probabilities"], strict=True) if n not in chosen)
            assert all(p >= 0.05 - 1e-12 for n, p in zip(NAMES, d["probabilities"], strict=True) if n in chosen)
        else:
            assert not d["reason"].endswith(RESTRICTED_SUFFIX)
        assert math.isclose(sum(d["probabilities"]), 1.0, rel_tol=1e-9)
    # A retried date answers the decision as made, whatever the available set says now.
    again = _next(api, key, "p1", 2, ["B"])
    assert again.status_code == 200 and again.json() == history[1]


def test_naming_every_arm_is_the_decision_without_the_field(api: Api) -> None:
    _, k1 = api.experiment_with_key(seed=3, **CONFIG)
    _, k2 = api.experiment_with_key(seed=3, **CONFIG)
    for day in range(1, 8):
        a = _next(api, k1, "same", day, None).json()
        b = _next(api, k2, "same", day, ["C", "B", "A"]).json()
        assert (a["arm"], a["probabilities"], a["reason"], b["available_arms"]) == (
            b["arm"], b["probabilities"], b["reason"], None)


def test_an_empty_or_unknown_set_is_refused_and_writes_nothing(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    assert_problem(_next(api, key, "new", 1, []), 422, "validation_error")
    problem = assert_problem(_next(api, key, "new", 1, ["A", "Z"]), 422, "unknown_arm")
    assert problem["unknown_arms"] == ["Z"]
    assert_problem(_next(api, key, "new", 1, "A"), 422, "validation_error")  # type: ignore[arg-type]
    assert_problem(api.c.get("/players/new", headers=key), 404, "player_not_found")
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM decisions")).scalar_one() == 0
    finally:
        engine.dispose()


def test_export_carries_the_available_set(api: Api) -> None:
    exp_id, key = api.experiment_with_key(**CONFIG)
    made = _play(api, key, "p1", 8)
    lines = api.c.get(f"/experiments/{exp_id}/export", params={"format": "jsonl"}, headers=ADMIN).text.splitlines()
    exported = [json.loads(line)["available_arms"] for line in lines]
    assert exported == [None if d["available_arms"] is None else [NAMES.index(n) for n in d["available_arms"]]
                        for d in made]
    body = api.c.get(f"/experiments/{exp_id}/export", params={"format": "csv"}, headers=ADMIN).text
    rows = list(csv.DictReader(io.StringIO(body)))
    assert [None if r["available_arms"] == "" else json.loads(r["available_arms"]) for r in rows] == exported
    assert exported[0] == [0, 2]  # day 1: A and C


def test_evaluation_computes_each_candidate_on_the_logged_available_set(api: Api) -> None:
    """The logging policy evaluated on its own log has every weight 1 only if its distribution is
    computed on the set each decision was made among (else the restricted days' weights differ)."""
    exp_id, key = api.experiment_with_key(seed=11, **CONFIG)
    for p in ("p1", "p2", "p3"):
        _play(api, key, p, 16)
    body = {"candidates": [{"name": "logging", **CONFIG}]}
    r = api.c.post(f"/experiments/{exp_id}/evaluate", json=body, headers=ADMIN)
    assert r.status_code == 200, r.text
    out = r.json()
    (logging,) = out["candidates"]
    assert logging["ess"] == out["decisions"] and logging["unsupported_share"] == 0
    assert math.isclose(logging["ips"]["estimate"], out["logged"]["mean_steps"], rel_tol=1e-9)


def _overflowing_snapshot(db_url: str, exp_id: int) -> None:
    """A stored prior whose means are at the float range's edge, as a degenerate fit could leave:
    the posterior overflows, so the policy's estimate is not finite."""
    params = {"params": {"oracle": "mean", "mean": [1e308] * 3, "tau2": [1.0] * 3, "mean_var": [1.0] * 3,
                         "sigma2": [1e6] * 3, "players": [5] * 3}, "players": 5, "observations": 30}
    engine = create_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(text(
                "INSERT INTO prior_snapshots (experiment_id, config_version, period, cutoff, params, players, "
                "observations, created_at) VALUES (:e, 1, 'manual:overflow', :t, :p, 5, 30, :t)"),
                {"e": exp_id, "t": dt.datetime(2024, 6, 1, tzinfo=dt.UTC), "p": json.dumps(params)})
    finally:
        engine.dispose()


def test_a_decision_the_policy_cannot_compute_answers_the_fallback(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key(strategy={"kind": "thompson"}, oracle={"kind": "mean"}, forced_pulls=1,
                                          pooling={"kind": "empirical_bayes"}, min_propensity=0.1)
    for day in range(1, 8):  # past the forced phase (two pulls of each arm), which uses no estimate
        for p in ("p1", "p2"):
            d = _next(api, key, p, day, None).json()
            assert api.reward(key, p, d["decision_id"], 2000 + 10 * day).status_code == 201
    _overflowing_snapshot(db_url, exp_id)
    r = _next(api, key, "p1", 8, None)
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["reason"] == "fallback" and d["probabilities"] == [1 / 3] * 3 and d["prior_snapshot_id"] is not None
    r = _next(api, key, "p2", 8, ["A", "C"])
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["reason"] == "fallback" + RESTRICTED_SUFFIX and d["probabilities"] == [0.5, 0.0, 0.5]
    assert d["arm"]["name"] in ("A", "C") and d["propensity"] == 0.5
