"""Prior snapshots through the API on SQLite and PostgreSQL: refresh and list, the decisions that
record and use them, bad input, faults (a database failure, a computation failure, no data), the
schedule, and the computation's independence of the rows' order on disk."""

from __future__ import annotations

import datetime as dt
import json
import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.bandit import player_key
from app.bandit.pooling import Prior, as_batch
from app.db import Database
from app.db.models import Decision, Player
from app.services import priors as priors_service
from app.services.experiments import compile_version
from tests.service.conftest import ADMIN, Api, assert_problem, experiment_body, make_settings

START = dt.date(2024, 6, 1)
POOLED = {"kind": "empirical_bayes"}
THOMPSON_MEAN = {"strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"}, "forced_pulls": 1}


def _count(db_url: str, sql: str, **params: Any) -> int:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(text(sql), params).scalar_one())
    finally:
        engine.dispose()


def _steps(player: str, day: int, arm: int) -> int:
    """A player-specific level, an arm effect and a wobble: players differ and arms differ."""
    level = 3000 + 400 * (sum(map(ord, player)) % 7)
    return level + 600 * arm + (day * 577 + len(player) * 131) % 900


def _play_day(api: Api, key: dict[str, str], players: list[str], day: int) -> list[dict[str, Any]]:
    """Day ``day`` (1-based) of every player: next-arm, then the reward."""
    date = (START + dt.timedelta(days=day - 1)).isoformat()
    out = []
    for p in players:
        r = api.next_arm(key, p, date)
        assert r.status_code == 201, r.text
        d = r.json()
        assert api.reward(key, p, d["decision_id"], _steps(p, day, d["arm"]["index"])).status_code == 201
        out.append(d)
    return out


def _refresh(api: Api, exp_id: int, body: dict[str, Any] | None = None) -> Any:
    return api.c.post(f"/experiments/{exp_id}/priors", json=body, headers=ADMIN)


def _core_decision(config: dict[str, Any], exp_id: int, player: str, history: list[dict[str, Any]],
                   params: str | None) -> tuple[int, list[float], str]:
    """The core's decision for the day after ``history`` (rewards as stored), pooled with ``params``."""
    compiled = compile_version(exp_id, 1, config)
    policy = compiled.policy
    arms = [d["arm"]["index"] for d in history]
    steps = [d["steps"] for d in history]
    state = policy.fold_one(arms, [0.0 if s is None else float(s) for s in steps], [s is not None for s in steps])
    day = len(history) + 1
    draws = policy.draws_one(player_key(compiled.config.seed, player), day)
    if params is None:
        d = policy.decide_one(state, day, *draws)
    else:
        d = policy.decide_one(state, day, *draws, prior=as_batch(policy.config, Prior.from_json(params)))
    return d.arm, list(d.probabilities), d.reason


def _stored_params(db_url: str, snapshot_id: int) -> str | None:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return conn.execute(text("SELECT params FROM prior_snapshots WHERE id = :i"), {"i": snapshot_id}).scalar()
    finally:
        engine.dispose()


PERSONAL = {"strategy": {"kind": "kg", "horizon": 30}, "oracle": {"kind": "mean"}, "forced_pulls": 0,
            "pooling": {"kind": "empirical_bayes", "model": "arms"}}


# KG(*) with a pilot over the regression oracle's lag-adjusted prior (docs/pooling.md, "Lag-adjusted arm effects")
RESID = {"strategy": {"kind": "kg", "horizon": 30, "pulls": 8, "pilot_day": 9},
         "oracle": {"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3, "reference_arm": 2,
                    "padding": "skip"},
         "forced_pulls": 0, "pooling": {"kind": "empirical_bayes", "coefficients": "residuals"}}


@pytest.mark.parametrize("config", [{"pooling": POOLED, **THOMPSON_MEAN}, PERSONAL, RESID],
                         ids=["thompson-levels", "kg-arms", "kgm-reg-resid"])
def test_refresh_then_decisions_use_and_record_the_snapshot(api: Api, db_url: str, config: dict[str, Any]) -> None:
    body = experiment_body(**config)
    exp_id, key = api.experiment_with_key(**{k: v for k, v in body.items() if k != "name"})
    players = [f"p{i}" for i in range(8)]
    before = [d for day in range(1, 6) for d in _play_day(api, key, players, day)]
    assert all(d["prior_snapshot_id"] is None for d in before)

    r = _refresh(api, exp_id)
    assert r.status_code == 201, r.text
    snap = r.json()
    assert snap["pooled"] is True and snap["experiment_id"] == exp_id and snap["config_version"] == 1
    assert snap["players"] == 8 and snap["observations"] == 40
    assert snap["period"].startswith("manual:")
    assert snap["params"]["params"]["oracle"] == config.get("oracle", {"kind": "mean"})["kind"]
    assert snap["params"]["params"].get("model", "levels") == config["pooling"].get("model", "levels")
    params = _stored_params(db_url, snap["id"])
    assert params is not None and json.loads(params) == snap["params"]

    config = api.c.get(f"/experiments/{exp_id}/versions/1", headers=ADMIN).json()
    config = {k: config[k] for k in ("strategy", "oracle", "forced_pulls", "seed", "min_propensity", "pooling")} | {
        "arms": [{"name": a["name"], "value": a["value"]} for a in config["arms"]]}
    after = _play_day(api, key, players, 6)
    differs = 0
    for p, d in zip(players, after, strict=True):
        assert d["prior_snapshot_id"] == snap["id"]
        history = api.c.get(f"/players/{p}/history", headers=key).json()["items"]
        assert [h["prior_snapshot_id"] for h in history] == [None] * 5 + [snap["id"]]
        arm, probabilities, reason = _core_decision(config, exp_id, p, history[:5], params)
        assert (d["arm"]["index"], d["probabilities"], d["reason"]) == (arm, probabilities, reason)
        differs += probabilities != _core_decision(config, exp_id, p, history[:5], None)[1]
        summary = api.c.get(f"/players/{p}", headers=key).json()
        assert summary["recent"][0]["prior_snapshot_id"] == snap["id"]
    assert differs > 0  # the prior changed some decisions: pooling is in effect

    # A replayed date answers the decision as made, with its snapshot.
    again = api.next_arm(key, "p0", (START + dt.timedelta(days=5)).isoformat())
    assert again.status_code == 200 and again.json()["prior_snapshot_id"] == snap["id"]


def test_same_cutoff_answers_the_same_snapshot_and_listing_pages(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key(pooling=POOLED, **THOMPSON_MEAN)
    players = ["a", "b", "c", "d"]
    for day in (1, 2, 3):
        _play_day(api, key, players, day)
    cutoff = (dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)).replace(microsecond=123456).isoformat()
    first = _refresh(api, exp_id, {"cutoff": cutoff})
    second = _refresh(api, exp_id, {"cutoff": cutoff})
    assert first.status_code == 201 and second.status_code == 200, (first.text, second.text)
    assert first.json() == second.json()
    assert first.json()["period"] == "manual:" + cutoff[:26].replace("+00:00", "") + "Z"
    newest = _refresh(api, exp_id)
    assert newest.status_code == 201
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots WHERE experiment_id = :e", e=exp_id) == 2

    page = api.c.get(f"/experiments/{exp_id}/priors", headers=ADMIN).json()
    assert page["total"] == 2 and [s["id"] for s in page["items"]] == [newest.json()["id"], first.json()["id"]]
    one = api.c.get(f"/experiments/{exp_id}/priors", params={"limit": 1, "offset": 1}, headers=ADMIN).json()
    assert [s["id"] for s in one["items"]] == [first.json()["id"]] and one["total"] == 2
    assert api.c.get(f"/experiments/{exp_id}/priors", params={"version": 2}, headers=ADMIN).json()["total"] == 0
    # The newest snapshot is the one decisions use.
    d = api.next_arm(key, "a", (START + dt.timedelta(days=3)).isoformat()).json()
    assert d["prior_snapshot_id"] == newest.json()["id"]


def test_no_data_snapshot_leaves_decisions_unpooled(api: Api) -> None:
    exp_id, key = api.experiment_with_key(pooling=POOLED, **THOMPSON_MEAN)
    r = _refresh(api, exp_id)
    assert r.status_code == 201, r.text
    snap = r.json()
    assert snap["pooled"] is False and snap["params"] is None and snap["players"] == snap["observations"] == 0
    # the same player of an unpooled twin decides the same, bit for bit
    twin_id, twin_key = api.experiment_with_key(**THOMPSON_MEAN)
    for day in (1, 2, 3):
        date = (START + dt.timedelta(days=day - 1)).isoformat()
        a, b = api.next_arm(key, "solo", date).json(), api.next_arm(twin_key, "solo", date).json()
        assert a["prior_snapshot_id"] == snap["id"] and b["prior_snapshot_id"] is None
        assert (a["arm"], a["probabilities"], a["reason"]) == (b["arm"], b["probabilities"], b["reason"])
        for k, d in ((key, a), (twin_key, b)):
            api.reward(k, "solo", d["decision_id"], 4000 + day)
    del twin_id


def test_bad_input_is_refused_and_changes_nothing(api: Api, db_url: str) -> None:
    exp_id, key = api.experiment_with_key(pooling=POOLED, **THOMPSON_MEAN)
    plain_id = api.create_experiment()["id"]
    url = f"/experiments/{exp_id}/priors"
    assert_problem(api.c.post(url), 401, "unauthorized")
    assert_problem(api.c.post(url, headers={"Authorization": "Bearer nope_x"}), 401, "invalid_key")
    assert_problem(api.c.post(url, headers=key), 403, "role_forbidden")
    assert_problem(api.c.get(url, headers=key), 403, "role_forbidden")
    assert_problem(api.c.post("/experiments/999999/priors", headers=ADMIN), 404, "experiment_not_found")
    assert_problem(api.c.get("/experiments/999999/priors", headers=ADMIN), 404, "experiment_not_found")
    assert_problem(api.c.post(f"/experiments/{plain_id}/priors", headers=ADMIN), 409, "pooling_not_configured")
    for body in ({"cutoff": "2024-06-01T00:00:00"}, {"cutoff": "yesterday"}, {"cutoff": 5}, {"other": 1}):
        problem = assert_problem(api.c.post(url, json=body, headers=ADMIN), 422, "validation_error")
        assert problem["errors"], problem
    future = (dt.datetime.now(dt.UTC) + dt.timedelta(hours=1)).isoformat()
    assert_problem(api.c.post(url, json={"cutoff": future}, headers=ADMIN), 422, "cutoff_in_future")
    assert_problem(api.c.post(url, content=b"{", headers={**ADMIN, "Content-Type": "application/json"}), 422,
                   "malformed_json")
    for params in ({"limit": 0}, {"limit": 501}, {"offset": -1}, {"version": 0}):
        assert_problem(api.c.get(url, params=params, headers=ADMIN), 422, "validation_error")
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots") == 0
    # an unauthenticated invalid request is a 401, not a 422
    assert_problem(api.c.post(url, json={"cutoff": "x"}), 401, "unauthorized")


def test_pooling_and_schedule_are_versioned(api: Api) -> None:
    exp = api.create_experiment(**THOMPSON_MEAN)
    assert exp["pooling"] is None and exp["prior_refresh"] is None
    url = f"/experiments/{exp['id']}"
    r = api.c.patch(url, json={"pooling": {"kind": "empirical_bayes", "min_players": 3},
                               "prior_refresh": {"daily_at_utc_hour": 3}}, headers=ADMIN)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == 2
    assert r.json()["pooling"] == {"kind": "empirical_bayes", "min_players": 3, "model": "levels", "coefficients": "every"}
    assert api.c.get(f"{url}/versions/1", headers=ADMIN).json()["pooling"] is None
    assert api.c.get(f"{url}/versions/2", headers=ADMIN).json()["prior_refresh"] == {"daily_at_utc_hour": 3}
    for bad in ({"prior_refresh": {"daily_at_utc_hour": 24}}, {"prior_refresh": {"daily_at_utc_hour": "3"}},
                {"pooling": {"kind": "nope"}}, {"pooling": {"kind": "empirical_bayes", "min_players": 1}},
                {"pooling": {"kind": "empirical_bayes", "model": "levels2"}},
                {"oracle": {"kind": "regression"}, "pooling": {"kind": "empirical_bayes", "model": "arms"}}):
        assert_problem(api.c.patch(url, json=bad, headers=ADMIN), 422, "validation_error")
    off = api.c.patch(url, json={"pooling": None}, headers=ADMIN).json()
    assert off["version"] == 3 and off["pooling"] is None and off["prior_refresh"] == {"daily_at_utc_hour": 3}


def test_snapshots_belong_to_their_version(api: Api) -> None:
    exp_id, key = api.experiment_with_key(pooling=POOLED, **THOMPSON_MEAN)
    for day in (1, 2, 3):
        _play_day(api, key, ["a", "b", "c"], day)
    v1 = _refresh(api, exp_id).json()
    assert api.c.patch(f"/experiments/{exp_id}", json={"seed": 7}, headers=ADMIN).json()["version"] == 2
    d = api.next_arm(key, "a", (START + dt.timedelta(days=3)).isoformat()).json()
    assert d["config_version"] == 2 and d["prior_snapshot_id"] is None  # no snapshot of version 2 yet
    v2 = _refresh(api, exp_id).json()
    assert v2["config_version"] == 2 and v2["id"] != v1["id"]
    assert v2["observations"] == 9  # every player's data, whichever version decided it
    e = api.next_arm(key, "b", (START + dt.timedelta(days=3)).isoformat()).json()
    assert e["prior_snapshot_id"] == v2["id"]


# --- faults ------------------------------------------------------------------------------------


def _pooled_with_snapshot(api: Api, days: int = 6, **config: Any) -> tuple[int, dict[str, str], dict[str, Any]]:
    exp_id, key = api.experiment_with_key(pooling=POOLED, **(THOMPSON_MEAN | config))
    for day in range(1, days + 1):
        _play_day(api, key, ["a", "b", "c", "d"], day)
    snap = _refresh(api, exp_id).json()
    assert snap["pooled"] is True
    return exp_id, key, snap


def test_a_computation_failure_answers_500_and_keeps_the_previous_snapshot(
    api: Api, db_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    exp_id, key, snap = _pooled_with_snapshot(api, days=10, oracle={"kind": "regression", "lags": 2})
    # A row the core cannot fold: an arm index beyond the experiment's arms (written behind the
    # service's back, as a damaged or hand-edited database would hold it).
    engine = create_engine(db_url)
    with engine.begin() as conn:
        pid = conn.execute(text("SELECT id FROM players WHERE experiment_id = :e AND external_id = 'a'"),
                           {"e": exp_id}).scalar_one()
        conn.execute(text("UPDATE decisions SET arm_index = 9 WHERE player_id = :p AND day = 1"), {"p": pid})
    engine.dispose()
    with caplog.at_level("ERROR", logger="stride.priors"):
        problem = assert_problem(_refresh(api, exp_id), 500, "prior_computation_failed")
    assert "IndexError" in problem["detail"]
    assert any("prior refresh of experiment" in r.getMessage() for r in caplog.records)
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots WHERE experiment_id = :e", e=exp_id) == 1
    d = api.next_arm(key, "b", (START + dt.timedelta(days=10)).isoformat())
    assert d.status_code == 201 and d.json()["prior_snapshot_id"] == snap["id"]


def test_a_database_failure_answers_503_and_keeps_the_previous_snapshot(
    make_client: Callable[..., TestClient], db_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    api = Api(make_client(sqlite_busy_timeout_ms=300))
    exp_id, key, snap = _pooled_with_snapshot(api)
    with _database_down(db_url), caplog.at_level("ERROR", logger="stride.priors"):
        assert_problem(_refresh(api, exp_id), 503, "database_unavailable")
    assert any("prior refresh of experiment" in r.getMessage() for r in caplog.records)
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots WHERE experiment_id = :e", e=exp_id) == 1
    for _ in range(3):  # a stale pooled connection may answer 503 once after the outage
        d = api.next_arm(key, "b", (START + dt.timedelta(days=6)).isoformat())
        if d.status_code != 503:
            break
    assert d.status_code == 201, d.text
    assert d.json()["prior_snapshot_id"] == snap["id"]
    again = _refresh(api, exp_id)
    assert again.status_code == 201 and again.json()["id"] > snap["id"]


class _database_down:
    """An outage of the test's database while inside: PostgreSQL refuses connections to it and
    drops those open; SQLite's file is held under an exclusive lock by another connection, so
    the service's writes (and, in rollback-journal mode, reads) fail after the busy timeout."""

    def __init__(self, db_url: str) -> None:
        self.url = db_url
        self._lock: sqlite3.Connection | None = None

    def __enter__(self) -> None:
        if self.url.startswith("sqlite"):
            path = self.url.removeprefix("sqlite:///")
            self._lock = sqlite3.connect(path, isolation_level=None)
            self._lock.execute("BEGIN EXCLUSIVE")
            return
        self._pg(False)

    def __exit__(self, *exc: object) -> None:
        if self._lock is not None:
            self._lock.execute("ROLLBACK")
            self._lock.close()
            return
        self._pg(True)

    def _pg(self, allow: bool) -> None:
        from sqlalchemy.engine import make_url

        url = make_url(self.url)
        admin = create_engine(url.set(database="postgres"), isolation_level="AUTOCOMMIT")
        try:
            with admin.connect() as conn:
                conn.execute(text(f'ALTER DATABASE "{url.database}" ALLOW_CONNECTIONS {str(allow).lower()}'))
                if not allow:
                    conn.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                      "WHERE datname = :d AND pid <> pg_backend_pid()"), {"d": url.database})
        finally:
            admin.dispose()


# --- the schedule ------------------------------------------------------------------------------------


def test_scheduled_period_and_cutoff() -> None:
    from app.schemas.experiments import PriorRefresh

    at3 = PriorRefresh(daily_at_utc_hour=3)
    cases = [
        (dt.datetime(2026, 12, 16, 2, 59, 59, tzinfo=dt.UTC), "daily:2026-12-15", dt.datetime(2026, 12, 15, 3, tzinfo=dt.UTC)),
        (dt.datetime(2026, 12, 16, 3, 0, tzinfo=dt.UTC), "daily:2026-12-16", dt.datetime(2026, 12, 16, 3, tzinfo=dt.UTC)),
        (dt.datetime(2026, 12, 16, 23, 0, tzinfo=dt.timezone(dt.timedelta(hours=-5))), "daily:2026-12-17",
         dt.datetime(2026, 12, 17, 3, tzinfo=dt.UTC)),
    ]
    for now, period, cutoff in cases:
        assert priors_service.scheduled_period(at3, now) == (period, cutoff)


def test_the_schedule_makes_one_snapshot_per_period(make_client: Callable[..., TestClient], db_url: str) -> None:
    now = [dt.datetime(2026, 3, 2, 2, 0, tzinfo=dt.UTC)]
    api = Api(make_client(clock=lambda: now[0], prior_refresh_poll_s=0))
    exp_id, key = api.experiment_with_key(pooling=POOLED, prior_refresh={"daily_at_utc_hour": 4}, **THOMPSON_MEAN)
    for day in range(1, 7):
        _play_day(api, key, ["a", "b", "c", "d", "e"], day)  # decided and rewarded at 02:00 on 2026-03-02
    scheduler = priors_service.PriorScheduler(api.c.app.state.db, api.c.app.state.versions,  # type: ignore[attr-defined]
                                              lambda: now[0], 1.0)
    assert scheduler.tick() == 1  # 02:00: the period of 03-01 04:00 is due, cut-off before any reward
    assert scheduler.tick() == 0
    now[0] = dt.datetime(2026, 3, 2, 5, 0, tzinfo=dt.UTC)
    assert scheduler.tick() == 1
    assert scheduler.tick() == 0
    items = api.c.get(f"/experiments/{exp_id}/priors", headers=ADMIN).json()["items"]
    assert [(s["period"], s["cutoff"][:19], s["pooled"], s["observations"]) for s in items] == [
        ("daily:2026-03-02", "2026-03-02T04:00:00", True, 30),
        ("daily:2026-03-01", "2026-03-01T04:00:00", False, 0),
    ]
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots") == 2


@pytest.mark.slow
def test_the_background_task_refreshes_when_due(make_client: Callable[..., TestClient], db_url: str) -> None:
    api = Api(make_client(prior_refresh_poll_s=0.2))
    exp_id, key = api.experiment_with_key(pooling=POOLED, prior_refresh={"daily_at_utc_hour": 0}, **THOMPSON_MEAN)
    import time

    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if _count(db_url, "SELECT count(*) FROM prior_snapshots WHERE experiment_id = :e", e=exp_id):
            break
        time.sleep(0.1)
    items = api.c.get(f"/experiments/{exp_id}/priors", headers=ADMIN).json()["items"]
    assert len(items) == 1 and items[0]["period"] == f"daily:{dt.datetime.now(dt.UTC).date().isoformat()}"
    time.sleep(0.6)  # more ticks: still one snapshot for the period
    assert _count(db_url, "SELECT count(*) FROM prior_snapshots WHERE experiment_id = :e", e=exp_id) == 1
    del key


def test_stopping_the_scheduler_waits_for_the_pass_in_its_thread(tmp_path: Path) -> None:
    """The app disposes the database right after stopping the scheduler; a pass still running in
    its worker thread (a thread cannot be cancelled) must have returned its connection by then."""
    import asyncio
    import threading
    import time

    events: list[str] = []
    started = threading.Event()

    class Slow(priors_service.PriorScheduler):
        def tick(self) -> int:
            started.set()
            time.sleep(0.5)
            events.append("pass done")
            return 0

    async def go() -> None:
        scheduler = Slow(None, None, lambda: dt.datetime.now(dt.UTC), 60.0)  # type: ignore[arg-type]
        scheduler.start()
        while not started.is_set():
            await asyncio.sleep(0.01)
        await scheduler.stop()
        events.append("stopped")

    asyncio.run(go())
    assert events == ["pass done", "stopped"]


# --- the computation ---------------------------------------------------------------------------


def _insert_rows(db_url: str, exp_id: int, players: list[tuple[str, list[tuple[int, int, int | None]]]],
                 at: dt.datetime) -> None:
    """Players (external id, [(day, arm, steps or None)]) and their decisions, made and rewarded
    at ``at``, inserted in the order given, each player's decisions in reverse day order."""
    engine = create_engine(db_url)
    with engine.begin() as conn:
        for ext, days in players:
            pid = conn.execute(
                Player.__table__.insert().values(experiment_id=exp_id, external_id=ext, created_at=at)
                .returning(Player.__table__.c.id)
            ).scalar_one()
            conn.execute(Decision.__table__.insert(), [
                {"id": f"dec_{exp_id}_{ext}_{day}", "player_id": pid, "day": day,
                 "date": START + dt.timedelta(days=day - 1), "arm_index": arm, "propensity": 0.5, "forced": False,
                 "config_version": 1, "steps": steps, "created_at": at, "rewarded_at": at if steps is not None else None}
                for day, arm, steps in reversed(days)
            ])
    engine.dispose()


def _histories(n_players: int, n_days: int, seed: int = 5) -> list[tuple[str, list[tuple[int, int, int | None]]]]:
    """Random histories: a level per player, an effect per arm and player, noise, a few missing rewards."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_players):
        level, effect = rng.normal(5000, 800), rng.normal(0, 300, size=3) + np.array([0, 300, 600])
        days: list[tuple[int, int, int | None]] = []
        for d in range(1, n_days + 1):
            arm = int(rng.integers(3))
            steps = None if rng.random() < 0.1 else max(0, int(level + effect[arm] + rng.normal(0, 700)))
            days.append((d, arm, steps))
        out.append((f"player-{i:03d}", days))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("oracle", [{"kind": "mean"}, {"kind": "regression", "lags": 3}], ids=["mean", "regression"])
def test_the_same_rows_in_another_order_give_the_same_bits(
    api: Api, db_url: str, tmp_path: Path, oracle: dict[str, Any]
) -> None:
    rows = _histories(60, 12)
    first = api.create_experiment(pooling=POOLED, strategy={"kind": "ucbt"}, oracle=oracle)["id"]
    other = api.create_experiment(pooling=POOLED, strategy={"kind": "ucbt"}, oracle=oracle)["id"]
    second = api.create_experiment(pooling=POOLED, strategy={"kind": "ucbt"}, oracle=oracle)["id"]
    ts = dt.datetime(2024, 6, 20, tzinfo=dt.UTC)
    _insert_rows(db_url, first, rows, ts)
    # The same players in another order, interleaved with another experiment's players, so that
    # their ids differ and other experiments' rows lie inside the id ranges read.
    shuffled = rows[1::2][::-1] + rows[0::2]
    for i, player in enumerate(shuffled):
        _insert_rows(db_url, second, [player], ts)
        if i % 5 == 0:
            _insert_rows(db_url, other, [(f"x{i}", [(1, 0, 99999), (2, 1, 1)])], ts)
    cutoff = dt.datetime(2024, 7, 1, tzinfo=dt.UTC)
    db = Database(db_url, make_settings(db_url, tmp_path))
    try:
        results = []
        for exp_id, chunk in ((first, 7), (second, 7), (second, 1000)):
            compiled = api.c.app.state.versions.get  # type: ignore[attr-defined]
            with db.transaction(write=False) as s:
                version = compiled(s, exp_id, 1)
            results.append(priors_service.compute_prior(db, version, exp_id, cutoff, players_per_chunk=chunk))
    finally:
        db.dispose()
    assert results[0].params is not None
    assert results[0] == results[1] == results[2]  # the JSON text: every float's bits
    assert results[0].players == 60
    assert results[0].observations == sum(s is not None for _, days in rows for _, _, s in days)
    # Through the API: the stored snapshots of both experiments hold the same text.
    a = _refresh(api, first, {"cutoff": "2024-07-01T00:00:00Z"}).json()
    b = _refresh(api, second, {"cutoff": "2024-07-01T00:00:00Z"}).json()
    assert _stored_params(db_url, a["id"]) == _stored_params(db_url, b["id"]) == results[0].params


def test_the_cutoff_bounds_the_data(api: Api, db_url: str) -> None:
    exp_id = api.create_experiment(pooling=POOLED, **THOMPSON_MEAN)["id"]
    rows = _histories(10, 6)
    _insert_rows(db_url, exp_id, rows[:5], dt.datetime(2024, 6, 10, tzinfo=dt.UTC))
    _insert_rows(db_url, exp_id, rows[5:], dt.datetime(2024, 6, 12, tzinfo=dt.UTC))
    early = _refresh(api, exp_id, {"cutoff": "2024-06-11T00:00:00Z"}).json()
    late = _refresh(api, exp_id, {"cutoff": "2024-06-12T00:00:00Z"}).json()
    assert early["players"] == 5 and late["players"] == 10
    assert early["params"] != late["params"]
