"""Real concurrent transactions: the service in a uvicorn process on loopback, many client threads
at once."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from sim.harness.server import ServerProcess
from tests.service.conftest import ADMIN, ADMIN_KEY, experiment_body

N_THREADS = 24


@pytest.fixture
def server(db_url: str) -> Iterator[ServerProcess]:
    """The service in a uvicorn process on the test's database (migrated by the fixture), with
    the event-loop-lag shedder off as in the in-process tests (make_settings)."""
    with ServerProcess(db_url, admin_key=ADMIN_KEY, migrate=False, env={"STRIDE_SHED_LAG_MS": "0"}) as s:
        yield s


def _setup(base: str, **overrides: Any) -> dict[str, str]:
    with httpx.Client(base_url=base) as c:
        exp = c.post("/experiments", json=experiment_body(**overrides), headers=ADMIN).json()
        key = c.post(f"/experiments/{exp['id']}/keys", headers=ADMIN).json()["key"]
    return {"Authorization": f"Bearer {key}"}


def _all_at_once(n: int, work: Callable[[int, httpx.Client], Any], base: str) -> list[Any]:
    """Run work(i, client) in n threads released together; each thread has its own connection."""
    barrier = threading.Barrier(n)
    results: list[Any] = [None] * n

    def run(i: int) -> None:
        with httpx.Client(base_url=base, timeout=60) as c:
            c.get("/healthz")  # open the connection before the barrier
            barrier.wait()
            try:
                results[i] = work(i, c)
            except Exception as exc:  # surfaced by the assertions below
                results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return results


def _scalar(db_url: str, sql: str) -> Any:
    engine = create_engine(db_url)
    with engine.connect() as conn:
        value = conn.execute(text(sql)).scalar_one()
    engine.dispose()
    return value


@pytest.mark.slow
def test_simultaneous_next_arm_for_one_player_day_gives_one_decision(server: ServerProcess, db_url: str) -> None:
    key = _setup(server.url)
    results = _all_at_once(
        N_THREADS, lambda i, c: c.post("/players/p1/next-arm", json={"date": "2024-06-01"}, headers=key), server.url
    )
    assert all(isinstance(r, httpx.Response) for r in results), results
    statuses = Counter(r.status_code for r in results)
    assert statuses == {201: 1, 200: N_THREADS - 1}, statuses
    assert len({r.json()["decision_id"] for r in results}) == 1
    assert len({(r.json()["arm"]["index"], r.json()["propensity"]) for r in results}) == 1
    assert _scalar(db_url, "SELECT count(*) FROM decisions") == 1
    assert _scalar(db_url, "SELECT count(*) FROM players") == 1


@pytest.mark.slow
def test_simultaneous_next_arm_for_many_dates_keeps_days_consistent(server: ServerProcess, db_url: str) -> None:
    """16 dates at once for one new player, three times: each request gets its date's decision or
    409 date_before_latest, never a 5xx (a deadlock or exhausted retries showed up here 1 in 3
    on PostgreSQL before the losers of a race took the player's row lock)."""
    key = _setup(server.url)
    dates = [f"2024-07-{d:02d}" for d in range(1, 17)]
    for player in ("p0", "p1", "p2"):
        results = _all_at_once(
            len(dates),
            lambda i, c, player=player: c.post(f"/players/{player}/next-arm", json={"date": dates[i]}, headers=key),
            server.url,
        )
        assert all(isinstance(r, httpx.Response) for r in results), results
        ok = [r.json() for r in results if r.status_code in (200, 201)]
        refused = [r for r in results if r.status_code not in (200, 201)]
        assert ok
        assert all(r.status_code == 409 and r.json()["code"] == "date_before_latest" for r in refused), [
            r.text for r in refused if r.status_code != 409 or r.json()["code"] != "date_before_latest"
        ]
        with httpx.Client(base_url=server.url) as c:
            hist = c.get(f"/players/{player}/history?limit=100", headers=key).json()["items"]
        assert [h["day"] for h in hist] == list(range(1, len(hist) + 1))
        assert [h["date"] for h in hist] == sorted(h["date"] for h in hist)  # day order == calendar order
        assert {d["decision_id"] for d in ok} == {h["decision_id"] for h in hist}


@pytest.mark.slow
def test_simultaneous_different_rewards_have_one_winner(server: ServerProcess, db_url: str) -> None:
    key = _setup(server.url)
    with httpx.Client(base_url=server.url) as c:
        d = c.post("/players/p/next-arm", json={"date": "2024-06-01"}, headers=key).json()
    results = _all_at_once(
        N_THREADS,
        lambda i, c: c.post(
            "/players/p/rewards", json={"decision_id": d["decision_id"], "steps": 1000 + i}, headers=key
        ),
        server.url,
    )
    assert all(isinstance(r, httpx.Response) for r in results), results
    statuses = Counter(r.status_code for r in results)
    assert statuses == {201: 1, 409: N_THREADS - 1}, statuses
    winner = next(r.json()["steps"] for r in results if r.status_code == 201)
    assert all(r.json()["stored_steps"] == winner for r in results if r.status_code == 409)
    assert _scalar(db_url, "SELECT steps FROM decisions") == winner


@pytest.mark.slow
def test_simultaneous_same_reward_is_idempotent(server: ServerProcess) -> None:
    key = _setup(server.url)
    with httpx.Client(base_url=server.url) as c:
        d = c.post("/players/p/next-arm", json={"date": "2024-06-01"}, headers=key).json()
    results = _all_at_once(
        N_THREADS,
        lambda i, c: c.post("/players/p/rewards", json={"decision_id": d["decision_id"], "steps": 777}, headers=key),
        server.url,
    )
    statuses = Counter(r.status_code for r in results)
    assert statuses == {201: 1, 200: N_THREADS - 1}, statuses


@pytest.mark.slow
def test_mixed_load_has_no_errors(server: ServerProcess, db_url: str) -> None:
    key = _setup(server.url, strategy={"kind": "ucbt"}, oracle={"kind": "mean"})
    days = 12

    def cycle(i: int, c: httpx.Client) -> list[int]:
        codes = []
        for day in range(1, days + 1):
            r = c.post(f"/players/w{i}/next-arm", json={"date": f"2024-08-{day:02d}"}, headers=key)
            codes.append(r.status_code)
            if r.status_code == 201:
                r2 = c.post(
                    f"/players/w{i}/rewards", json={"decision_id": r.json()["decision_id"], "steps": 5000 + day},
                    headers=key,
                )
                codes.append(r2.status_code)
        return codes

    results = _all_at_once(16, cycle, server.url)
    assert all(isinstance(r, list) for r in results), results
    assert Counter(code for r in results for code in r) == {201: 16 * days * 2}
    assert _scalar(db_url, "SELECT count(*) FROM decisions WHERE steps IS NOT NULL") == 16 * days
