"""Prior snapshots with several API processes on one database (uvicorn processes on loopback,
SQLite and PostgreSQL): many simultaneous refreshes of one period make exactly one snapshot (every
caller gets the winner) and compute it once (the database's process lock: the others wait and
find it), the processes' schedulers make and compute one snapshot per period, and a process
killed in the middle of a refresh leaves no snapshot behind."""

from __future__ import annotations

import datetime as dt
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from sqlalchemy import create_engine, text

from sim.bench.priors import populate
from sim.harness.api import LiveServer, admin_headers
from sim.harness.backends import Backend
from tests.live import make_backend

POOLED = {
    "arms": [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}],
    "strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"}, "forced_pulls": 1, "seed": 1,
    "calendar": "virtual", "pooling": {"kind": "empirical_bayes"},
}


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Backend]:
    b = make_backend(request.param, tmp_path_factory, "rel_prior_races")
    try:
        yield b
    finally:
        b.close()


def _servers(backend: Backend, logdir: Path, n: int, env: dict[str, str]) -> list[LiveServer]:
    servers = [LiveServer(backend.url, logdir / f"server{i}.log", env=env) for i in range(n)]
    for s in servers:
        s.start()
    return servers


def _snapshots(url: str, exp_id: int) -> list[tuple[int, str, int, int, bool]]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text(
                "SELECT id, period, players, observations, params IS NOT NULL FROM prior_snapshots "
                "WHERE experiment_id = :e ORDER BY id"), {"e": exp_id}).all()
            return [tuple(r) for r in rows]  # type: ignore[misc]
    finally:
        engine.dispose()


def _computations(servers: list[LiveServer]) -> int:
    """Prior computations run by the servers' processes (``stride_prior_computations_total``)."""
    total = 0.0
    for s in servers:
        body = httpx.get(f"{s.base_url}/metrics", timeout=30).text
        total += sum(float(line.split()[-1]) for line in body.splitlines()
                     if line.startswith("stride_prior_computations_total"))
    return int(total)


def _experiment(base_url: str, **extra: object) -> int:
    with httpx.Client(base_url=base_url, timeout=30) as c:
        r = c.post("/experiments", json={**POOLED, "name": f"race-{time.monotonic_ns()}", **extra},
                   headers=admin_headers())
        assert r.status_code == 201, r.text
        return int(r.json()["id"])


@pytest.mark.slow
def test_simultaneous_refreshes_of_one_period_make_one_snapshot(backend: Backend, tmp_path: Path) -> None:
    servers = _servers(backend, tmp_path, 3, {"STRIDE_PRIOR_REFRESH_POLL_S": "0"})
    try:
        exp_id = _experiment(servers[0].base_url)
        populate(backend.url, exp_id, 3000, 10, seed=4)  # a computation long enough to overlap
        cutoff = (dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)).isoformat()
        barrier = threading.Barrier(24)

        def post(i: int) -> tuple[int, dict[str, object]]:
            with httpx.Client(base_url=servers[i % 3].base_url, timeout=120) as c:
                barrier.wait()
                r = c.post(f"/experiments/{exp_id}/priors", json={"cutoff": cutoff}, headers=admin_headers())
                return r.status_code, r.json()

        with ThreadPoolExecutor(24) as pool:
            answers = list(pool.map(post, range(24)))
        computed = _computations(servers)
    finally:
        for s in servers:
            s.stop()
    statuses = sorted(s for s, _ in answers)
    assert statuses == [200] * 23 + [201], answers
    assert len({a["id"] for _, a in answers}) == 1
    assert len({str(a["params"]) for _, a in answers}) == 1
    rows = _snapshots(backend.url, exp_id)
    assert len(rows) == 1 and rows[0][2:] == (3000, 30000, True)
    assert computed == 1


@pytest.mark.slow
def test_the_schedulers_of_several_processes_make_one_snapshot_per_period(backend: Backend, tmp_path: Path) -> None:
    servers = _servers(backend, tmp_path, 3, {"STRIDE_PRIOR_REFRESH_POLL_S": "0.2"})
    try:
        exp_id = _experiment(servers[0].base_url)
        populate(backend.url, exp_id, 3000, 10, seed=5)  # a computation long enough to overlap
        with httpx.Client(base_url=servers[0].base_url, timeout=30) as c:  # now the schedule starts
            r = c.patch(f"/experiments/{exp_id}", json={"prior_refresh": {"daily_at_utc_hour": 0}},
                        headers=admin_headers())
            assert r.status_code == 200, r.text
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not _snapshots(backend.url, exp_id):
            time.sleep(0.1)
        time.sleep(2.0)  # about ten more ticks of every process
        rows = _snapshots(backend.url, exp_id)
        computed = _computations(servers)
        logs = "".join(s.log_text() for s in servers)
    finally:
        for s in servers:
            s.stop()
    today = dt.datetime.now(dt.UTC).date()
    assert [r[1] for r in rows] in (
        [f"daily:{today.isoformat()}"],
        [f"daily:{(today - dt.timedelta(days=1)).isoformat()}", f"daily:{today.isoformat()}"],  # across midnight
    ), rows
    assert computed == len(rows)
    assert logs.count("INFO stride.priors: prior snapshot") == len(rows)  # the service's log, one line a snapshot
    assert "Traceback" not in logs


@pytest.mark.slow
def test_a_process_killed_during_a_refresh_leaves_no_snapshot(tmp_path_factory: pytest.TempPathFactory,
                                                               tmp_path: Path) -> None:
    backend = make_backend("sqlite", tmp_path_factory, "rel_prior_kill")
    server = LiveServer(backend.url, tmp_path / "server.log", env={"STRIDE_PRIOR_REFRESH_POLL_S": "0"})
    server.start()
    try:
        exp_id = _experiment(server.base_url)
        populate(backend.url, exp_id, 10_000, 40, seed=5)
        with httpx.Client(base_url=server.base_url, timeout=300) as c:
            first = c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2026-06-01T00:00:00Z"},
                           headers=admin_headers())
            assert first.status_code == 201, first.text

        def running() -> bool:
            metrics = httpx.get(f"{server.base_url}/metrics", timeout=10).text
            return "stride_prior_refreshes_running 1.0" in metrics

        failed: list[BaseException] = []

        def refresh() -> None:
            try:
                with httpx.Client(base_url=server.base_url, timeout=300) as c:
                    c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2026-06-02T00:00:00Z"},
                           headers=admin_headers())
            except httpx.HTTPError as exc:
                failed.append(exc)

        th = threading.Thread(target=refresh)
        th.start()
        deadline = time.monotonic() + 60
        while not running() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert th.is_alive() and running()  # the refresh is computing and has not answered
        server.kill()
        th.join(30)
        assert failed and not th.is_alive()  # the connection died with the process
        rows = _snapshots(backend.url, exp_id)
        assert [r[1] for r in rows] == ["manual:2026-06-01T00:00:00.000000Z"]  # nothing of the killed one

        server.start()
        with httpx.Client(base_url=server.base_url, timeout=300) as c:
            again = c.post(f"/experiments/{exp_id}/priors", json={"cutoff": "2026-06-02T00:00:00Z"},
                           headers=admin_headers())
        assert again.status_code == 201, again.text
        assert again.json()["params"] == first.json()["params"]  # the same rows: the same prior
        assert len(_snapshots(backend.url, exp_id)) == 2
    finally:
        server.stop()
        backend.close()
