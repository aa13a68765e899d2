"""The day's context through the API (next-arm's ``context``) on SQLite and PostgreSQL: decisions
equal the core's in each day's context, the context is stored, answered in the history and
exported, and a context the features do not accept is refused with nothing written."""

from __future__ import annotations

import datetime as dt
import json
from typing import Any

import numpy as np
import pytest
from sqlalchemy import create_engine, text

from app.bandit import BanditConfig, Policy, PriorBatch, fit_prior, player_key
from app.bandit.pooling import Prior
from tests.service.conftest import ADMIN, Api, assert_problem

START = dt.date(2024, 6, 1)
FEATURES = [
    {"name": "weekend", "kind": "binary", "missing": False},
    {"name": "temp", "kind": "numeric", "low": -20.0, "high": 45.0, "missing": 15.0},
    {"name": "weather", "kind": "categorical", "levels": ["sun", "rain", "snow"]},
]
ORACLE = {"kind": "regression", "lags": 1, "ridge": 0.01, "context": FEATURES, "arm_effects": "indicator",
          "interactions": ["weekend"]}
CONFIG = {"strategy": {"kind": "egreedy", "epsilon": 0.2}, "oracle": ORACLE, "forced_pulls": 1}


def _date(day: int) -> str:
    return (START + dt.timedelta(days=day - 1)).isoformat()


def _context(day: int) -> dict[str, Any] | None:
    if day % 5 == 0:
        return None  # not sent: every feature missing
    ctx: dict[str, Any] = {"weekend": day % 7 in (5, 6), "temp": [3, 12.5, None, 30][day % 4]}
    if day % 3:
        ctx["weather"] = ["sun", "rain", "snow"][day % 3]
    return ctx


def _next(api: Api, key: dict[str, str], player: str, day: int, context: Any) -> Any:
    body: dict[str, Any] = {"date": _date(day)}
    if context is not None:
        body["context"] = context
    return api.c.post(f"/players/{player}/next-arm", json=body, headers=key)


THOMPSON = {**CONFIG, "strategy": {"kind": "thompson"}}  # correlated arms: app.bandit.cubature


@pytest.mark.parametrize(("config", "reason", "days"), [(CONFIG, "exploit", 14), (THOMPSON, "sample", 30)],
                         ids=["egreedy", "thompson"])
def test_decisions_in_context_are_the_cores_and_the_context_is_kept(api: Api, config: dict[str, Any],
                                                                     reason: str, days: int) -> None:
    """(Thompson: 30 days, so that the fit has residual degrees of freedom and the arms' joint
    posterior decides from some day on.)"""
    exp_id, key = api.experiment_with_key(seed=11, **config)
    made = []
    for day in range(1, days + 1):
        r = _next(api, key, "p1", day, _context(day))
        assert r.status_code == 201, r.text
        d = r.json()
        if day % 4:
            weekend = bool(_context(day) and _context(day)["weekend"])  # type: ignore[index]
            steps = 4000 + (2500 if weekend == (d["arm"]["index"] == 1) else 0) + 17 * day
            assert api.reward(key, "p1", d["decision_id"], steps).status_code == 201
        made.append(d)
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **config))
    history = api.c.get("/players/p1/history", headers=key).json()["items"]
    contexts = []
    for t, (d, h) in enumerate(zip(made, history, strict=True)):
        sent = _context(t + 1)
        kept = None if sent is None else {k: v for k, v in sent.items() if v is not None}
        assert d["context"] == kept and h["context"] == kept
        arms = [x["arm"]["index"] for x in history[:t]]
        steps = [x["steps"] for x in history[:t]]
        state = policy.fold_one(arms, [0.0 if s is None else float(s) for s in steps], [s is not None for s in steps],
                                contexts)
        today = policy.encode_context(kept)
        want = policy.decide_one(state, t + 1, *policy.draws_one(player_key(11, "p1"), t + 1), context=today)
        assert (d["arm"]["index"], tuple(d["probabilities"]), d["reason"]) == (want.arm, want.probabilities,
                                                                              want.reason)
        contexts.append(today)
    assert {d["reason"] for d in made} >= {"forced", reason}
    # a retried date answers the decision as made, whatever context it sends now
    again = _next(api, key, "p1", 2, {"weekend": True})
    assert again.status_code == 200 and again.json() == history[1]
    lines = api.c.get(f"/experiments/{exp_id}/export", params={"format": "jsonl"}, headers=ADMIN).text.splitlines()
    assert [json.loads(line)["context"] for line in lines] == [h["context"] for h in history]
    csv_text = api.c.get(f"/experiments/{exp_id}/export", headers=ADMIN).text
    assert csv_text.splitlines()[0].endswith(",plan_id,context")


def test_a_context_the_features_do_not_accept_writes_nothing(api: Api, db_url: str) -> None:
    _, key = api.experiment_with_key(**CONFIG)
    for context, feature, reason in [
        ({"wind": 3}, "wind", "unknown"),
        ({"temp": "warm"}, "temp", "type"),
        ({"temp": 46}, "temp", "range"),
        ({"weekend": 1}, "weekend", "type"),
        ({"weather": "fog"}, "weather", "range"),
        ({"weather": ["sun"]}, "weather", "type"),
    ]:
        problem = assert_problem(_next(api, key, "new", 1, context), 422, "invalid_context")
        assert (problem["feature"], problem["reason"]) == (feature, reason)
    assert_problem(_next(api, key, "new", 1, ["weekend"]), 422, "validation_error")
    assert_problem(api.c.get("/players/new", headers=key), 404, "player_not_found")
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM decisions")).scalar_one() == 0
    finally:
        engine.dispose()
    # an experiment without features: an empty context is no context, any feature is unknown
    _, plain = api.experiment_with_key(strategy={"kind": "ucbt"})
    assert _next(api, plain, "q", 1, {}).status_code == 201
    assert_problem(_next(api, plain, "q", 2, {"weekend": True}), 422, "invalid_context")


def _weekend(day: int) -> dict[str, Any] | None:
    return None if day % 7 == 0 else {"weekend": day % 3 == 0}  # none sent: missing, the default false


def test_a_prior_snapshot_folds_each_decision_in_its_context(api: Api) -> None:
    """Pooling with context features: the snapshot's prior is the core's fit_prior over every
    player's history folded with its decisions' stored contexts, and the next decisions are the
    core's pooled decisions in their day's context."""
    small = {**ORACLE, "lags": 0, "context": FEATURES[:1]}  # 6 coefficients: fitted from 10 days
    config = {**CONFIG, "strategy": {"kind": "ucbt"}, "oracle": small, "pooling": {"kind": "empirical_bayes"}}
    exp_id, key = api.experiment_with_key(seed=5, **config)
    players = [f"p{i}" for i in range(6)]
    for day in range(1, 11):
        for i, p in enumerate(players):
            d = _next(api, key, p, day, _weekend(day + i))
            assert d.status_code == 201, d.text
            weekend = (day + i) % 3 == 0
            steps = 3000 + 300 * i + (2500 if weekend == (d.json()["arm"]["index"] == 1) else 0) + 31 * day
            assert api.reward(key, p, d.json()["decision_id"], steps).status_code == 201
    r = api.c.post(f"/experiments/{exp_id}/priors", headers=ADMIN)
    assert r.status_code == 201, r.text
    snap = r.json()
    assert snap["pooled"] is True and snap["players"] == 6
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), **{k: v for k, v in config.items()}))
    histories = {p: api.c.get(f"/players/{p}/history", headers=key).json()["items"] for p in players}

    def basis(items: list[dict[str, Any]]) -> tuple[list[int], list[float], list[bool], list[list[float]]]:
        return ([h["arm"]["index"] for h in items], [float(h["steps"] or 0) for h in items],
                [h["steps"] is not None for h in items], [policy.encode_context(h["context"]) for h in items])

    cols = [basis(histories[p]) for p in players]
    state = policy.fold(np.array([c[0] for c in cols]), np.array([c[1] for c in cols]),
                        np.array([c[2] for c in cols]), np.array([c[3] for c in cols]))
    want = fit_prior(policy.config, state)
    assert want is not None and Prior.from_json(json.dumps(snap["params"])).params == want.params
    batch = PriorBatch.of(policy.config, [want])
    for i, p in enumerate(players):
        sent = _weekend(11 + i)
        d = _next(api, key, p, 11, sent).json()
        assert d["prior_snapshot_id"] == snap["id"]
        kept = None if sent is None else {k: v for k, v in sent.items() if v is not None}
        one = policy.fold_one(*basis(histories[p]))
        got = policy.decide_one(one, 11, *policy.draws_one(player_key(5, p), 11), prior=batch,
                                context=policy.encode_context(kept))
        assert (d["arm"]["index"], tuple(d["probabilities"]), d["reason"]) == (got.arm, got.probabilities, got.reason)
