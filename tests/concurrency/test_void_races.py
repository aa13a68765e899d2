"""Voids racing next-arms and rewards for one player, over real HTTP: the log stays whole."""

from __future__ import annotations

import datetime as dt
import itertools
import threading
import time
from collections import Counter
from typing import Any

import httpx
import pytest

from app.repositories.players import LogRow, PlayerLog
from app.services.experiments import compile_version
from app.services.players import compute_decision
from sim.harness.server import ServerProcess
from tests.service.conftest import ADMIN, ADMIN_KEY, experiment_body

START = dt.date(2024, 1, 1)
DECISIONS = 120  # next-arm calls in all


def _run(base: str, key: dict[str, str], exp_id: int, rewards: bool) -> tuple[set[str], Counter[str]]:
    dates = itertools.count()
    created: set[str] = set()
    seen: Counter[str] = Counter()
    lock = threading.Lock()
    done = threading.Event()
    errors: list[BaseException] = []

    def note(what: str, r: httpx.Response) -> None:
        code = r.json().get("code", "") if r.status_code >= 400 else ""
        with lock:
            seen[f"{what} {r.status_code} {code}".strip()] += 1

    def decide(c: httpx.Client) -> None:
        while (n := next(dates)) < DECISIONS:
            r = c.post("/players/p/next-arm", json={"date": (START + dt.timedelta(days=n)).isoformat()}, headers=key)
            note("next-arm", r)
            if r.status_code == 201:
                with lock:
                    created.add(r.json()["decision_id"])
                    newest[0] = r.json()
            time.sleep(0.03)  # room for the voids between decisions

    newest: list[dict[str, Any] | None] = [None]  # the last decision a next-arm created

    def latest(c: httpx.Client) -> dict[str, Any] | None:
        time.sleep(0.002)
        with lock:
            return newest[0]

    def void(c: httpx.Client) -> None:
        while not done.is_set():
            d = latest(c)
            if d is not None:
                url = f"/experiments/{exp_id}/players/p/decisions/{d['decision_id']}/void"
                note("void", c.post(url, headers=ADMIN))

    def reward(c: httpx.Client) -> None:
        while not done.is_set():
            d = latest(c)
            if d is not None and d["day"] % 2 == 0:  # odd days are left to the voids
                body = {"decision_id": d["decision_id"], "steps": 1000 + d["day"]}
                note("reward", c.post("/players/p/rewards", json=body, headers=key))
            time.sleep(0.03)

    def run(work: Any) -> None:
        try:
            with httpx.Client(base_url=base, timeout=60) as c:
                work(c)
        except BaseException as exc:
            errors.append(exc)

    deciders = [threading.Thread(target=run, args=(decide,)) for _ in range(4)]
    others = [threading.Thread(target=run, args=(void,)) for _ in range(2)]
    if rewards:
        others.append(threading.Thread(target=run, args=(reward,)))
    for t in deciders + others:
        t.start()
    for t in deciders:
        t.join(timeout=120)
    done.set()
    for t in others:
        t.join(timeout=60)
    assert not errors, errors
    return created, seen


@pytest.mark.slow
@pytest.mark.parametrize("rewards", [False, True], ids=["voids", "voids+rewards"])
def test_voids_racing_next_arms_keep_the_log_whole(db_url: str, rewards: bool) -> None:
    body = experiment_body()
    server_cm = ServerProcess(db_url, admin_key=ADMIN_KEY, migrate=False, env={"STRIDE_SHED_LAG_MS": "0"})
    with server_cm as server, httpx.Client(base_url=server.url, timeout=60) as c:
        exp_id = c.post("/experiments", json=body, headers=ADMIN).json()["id"]
        key = {"Authorization": "Bearer " + c.post(f"/experiments/{exp_id}/keys", headers=ADMIN).json()["key"]}
        created, seen = _run(server.url, key, exp_id, rewards)
        history = c.get("/players/p/history", params={"limit": 500}, headers=key).json()["items"]
        kept = {d["decision_id"] for d in history}
        voided = {}
        for decision_id in created - kept:  # voiding again answers the audit record
            r = c.post(f"/experiments/{exp_id}/players/p/decisions/{decision_id}/void", headers=ADMIN)
            assert r.status_code == 200, (decision_id, r.text)
            voided[decision_id] = r.json()["decision"]
    allowed = {
        "next-arm 201", "next-arm 200", "next-arm 409 date_before_latest", "next-arm 409 concurrent_decision",
        "void 200", "void 409 decision_rewarded", "void 409 decision_not_latest", "void 404 decision_not_found",
        "reward 201", "reward 200", "reward 404 decision_not_found",
    }
    assert set(seen) <= allowed, seen
    assert seen["void 200"] >= 1 and seen["next-arm 201"] >= 10, seen  # the race did happen

    # Whole: days 1..n without a gap, dates in day order; every created decision is either in
    # the log or voided (with no reward), never both.
    assert [d["day"] for d in history] == list(range(1, len(history) + 1))
    assert [d["date"] for d in history] == sorted({d["date"] for d in history})
    assert created == kept | set(voided) and 0 < len(voided) <= seen["void 200"]
    assert all(d["steps"] is None for d in voided.values())

    if not rewards:
        # Every decision was computed from exactly the log before it (rewards would add steps later).
        config = {k: body[k] for k in ("arms", "strategy", "oracle", "forced_pulls", "seed")}
        compiled = compile_version(exp_id, 1, config)
        for i, d in enumerate(history):
            log = PlayerLog.of(
                LogRow(h["day"], dt.date.fromisoformat(h["date"]), h["arm"]["index"], None) for h in history[:i]
            )
            expected = compute_decision(compiled, "p", log)
            assert (d["arm"]["index"], d["propensity"]) == (expected.arm, expected.propensity), d
