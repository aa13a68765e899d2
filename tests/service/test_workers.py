"""The CPU-heavy requests run in a worker process: on a live server (uvicorn on loopback, SQLite),
decisions served by the same process complete while an evaluation runs, the CPU time of an
evaluation and of a prior's computation is spent in a child process of the server, and their
answers equal the ones computed in the API process (``worker_processes`` = 0). A worker killed
with SIGKILL, during an evaluation, during a prior's computation or while idle, is replaced."""

from __future__ import annotations

import datetime as dt
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine

from app.db.models import Decision, Player
from app.settings import Settings
from sim.bench.priors import populate
from sim.harness.procs import process_tree, sample_processes
from sim.harness.server import ServerProcess

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]
LOGGING = {"strategy": {"kind": "egreedy", "epsilon": 0.11}, "oracle": {"kind": "mean"}, "min_propensity": 0.05}
CANDIDATES = [
    {"name": "ucbt", "strategy": {"kind": "ucbt"}, "min_propensity": 0.05},
    {"name": "egreedy_reg", "strategy": {"kind": "egreedy", "epsilon": 0.1}, "oracle": {"kind": "regression"}},
]
PLAYERS, DAYS = 400, 70


def _fill(url: str, experiment_id: int) -> int:
    """PLAYERS x DAYS logged decisions (a floored distribution, 10 % of rewards missing) written
    straight into the decision tables; returns the number of rewarded decisions."""
    rng = np.random.default_rng(5)
    probs = 0.05 + 0.85 * rng.dirichlet(np.ones(3), size=(PLAYERS, DAYS))
    arms = (rng.random((PLAYERS, DAYS, 1)) > np.cumsum(probs, axis=2)).sum(axis=2).clip(0, 2)
    steps = rng.poisson(6000 + 800 * arms).astype(float)
    steps[rng.random((PLAYERS, DAYS)) < 0.1] = np.nan
    now, start = dt.datetime(2026, 1, 1, tzinfo=dt.UTC), dt.date(2026, 1, 1)
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(Player.__table__.insert(), [
            {"experiment_id": experiment_id, "external_id": f"p{i}", "created_at": now} for i in range(PLAYERS)])
        ids = [r[0] for r in conn.exec_driver_sql(
            f"SELECT id FROM players WHERE experiment_id = {experiment_id} ORDER BY id")]
        rows: list[dict[str, Any]] = []
        for i, pid in enumerate(ids):
            for t in range(DAYS):
                a, s, p = int(arms[i, t]), steps[i, t], probs[i, t].tolist()
                rows.append({
                    "id": f"dec_{experiment_id}_{i:06d}_{t:03d}", "player_id": pid, "day": t + 1,
                    "date": start + dt.timedelta(days=t), "arm_index": a, "propensity": p[a], "forced": False,
                    "config_version": 1, "steps": None if np.isnan(s) else int(s), "created_at": now,
                    "rewarded_at": None if np.isnan(s) else now, "probabilities": p, "reason": "explore",
                })
        conn.execute(Decision.__table__.insert(), rows)
    engine.dispose()
    return int((~np.isnan(steps)).sum())


def _setup(server: ServerProcess, name: str = "logged") -> tuple[dict[str, str], int, int, dict[str, str]]:
    admin = {"Authorization": f"Bearer {server.admin_key}"}
    exp = httpx.post(f"{server.url}/experiments", json={"name": name, "arms": ARMS, **LOGGING}, headers=admin)
    assert exp.status_code == 201, exp.text
    assert server.database_url is not None
    rewarded = _fill(server.database_url, exp.json()["id"])
    live = httpx.post(f"{server.url}/experiments", json={"name": f"{name} live", "arms": ARMS, **LOGGING},
                      headers=admin)
    key = httpx.post(f"{server.url}/experiments/{live.json()['id']}/keys", headers=admin)
    assert key.status_code == 201, key.text
    return admin, exp.json()["id"], rewarded, {"Authorization": f"Bearer {key.json()['key']}"}


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with ServerProcess(env={"STRIDE_WORKER_PROCESSES": "1"}) as s:
        yield s


@pytest.mark.slow
def test_decisions_are_served_while_an_evaluation_runs_in_a_worker_process(server: ServerProcess) -> None:
    admin, exp_id, rewarded, client = _setup(server)
    url = f"{server.url}/experiments/{exp_id}/evaluate"
    body = {"candidates": CANDIDATES}
    first = httpx.post(url, json=body, headers=admin, timeout=300)  # starts the worker
    assert first.status_code == 200, first.text
    assert first.json()["decisions"] == rewarded
    root = server.pid
    workers = [p for p in process_tree(root) if p != root]
    assert len(workers) >= 1  # the pool's process (and multiprocessing's resource tracker), children of the server

    # CPU time of one evaluation, by process: the work is the worker's, not the API process's.
    before_api, before_workers = sample_processes([root]).cpu_s, sample_processes(workers).cpu_s
    again = httpx.post(url, json=body, headers=admin, timeout=300)
    api_cpu = sample_processes([root]).cpu_s - before_api
    worker_cpu = sample_processes(workers).cpu_s - before_workers
    assert again.status_code == 200 and again.json() == first.json()
    assert worker_cpu > 0 and api_cpu < worker_cpu

    # Decisions on another experiment complete while an evaluation is in flight.
    done = threading.Event()
    result: dict[str, Any] = {}

    def evaluate() -> None:
        result["response"] = httpx.post(url, json=body, headers=admin, timeout=300)
        done.set()

    thread = threading.Thread(target=evaluate)
    thread.start()
    served_during = 0
    with httpx.Client(base_url=server.url, headers=client, timeout=60) as http:
        day = 0
        while not done.is_set() and day < 10_000:
            r = http.post(f"/players/live{day}/next-arm")
            assert r.status_code in (200, 201), r.text
            if not done.is_set():
                served_during += 1
            day += 1
    thread.join()
    assert result["response"].status_code == 200 and result["response"].json() == first.json()
    assert served_during >= 1


@pytest.mark.slow
def test_worker_answers_like_the_api_process() -> None:
    """The same experiment evaluated in the worker and in the API process (worker_processes = 0).
    (The problems the worker raises, 404 / 413 / 422 with their fields, are in test_study.py,
    whose app runs evaluations in its worker by default.)"""
    answers = []
    for workers in ("1", "0"):
        with ServerProcess(env={"STRIDE_WORKER_PROCESSES": workers}) as s:
            admin, exp_id, _, _ = _setup(s)
            r = httpx.post(f"{s.url}/experiments/{exp_id}/evaluate", json={"candidates": CANDIDATES},
                           headers=admin, timeout=300)
            assert r.status_code == 200, r.text
            answers.append(r.json())
            children = len(process_tree(s.pid)) - 1  # the pool's worker (and multiprocessing's resource tracker)
            assert children >= 1 if workers == "1" else children == 0
    assert answers[0] == answers[1]


def _pool_worker(server: ServerProcess) -> int:
    """The pid of the server's one evaluation worker (a spawned child, not the resource tracker)."""
    found = []
    for pid in process_tree(server.pid)[1:]:
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmdline:
            found.append(pid)
    assert len(found) == 1, found
    return found[0]


def _wait_reaped(server: ServerProcess, pid: int) -> None:
    """Until the pool has noticed ``pid`` died and joined it (it is then no longer the server's child)."""
    deadline = time.monotonic() + 30
    while pid in process_tree(server.pid):
        assert time.monotonic() < deadline, f"worker {pid} still not reaped"
        time.sleep(0.05)


def _post_and_kill_the_worker(server: ServerProcess, url: str, body: dict[str, Any],
                              admin: dict[str, str]) -> int:
    """POST ``body`` to ``url``, SIGKILL the server's worker once it is working on it (its CPU
    time rose), check the request's 503 ``worker_failed``; the killed worker's pid."""
    worker = _pool_worker(server)
    result: dict[str, Any] = {}
    thread = threading.Thread(target=lambda: result.update(r=httpx.post(url, json=body, headers=admin, timeout=300)))
    idle_cpu = sample_processes([worker]).cpu_s
    thread.start()
    deadline = time.monotonic() + 60
    while sample_processes([worker]).cpu_s < idle_cpu + 0.1:
        assert thread.is_alive() and time.monotonic() < deadline, "the request did not start in the worker"
        time.sleep(0.01)
    os.kill(worker, signal.SIGKILL)
    thread.join()
    failed: httpx.Response = result["r"]
    assert failed.status_code == 503, failed.text
    assert failed.headers["content-type"].startswith("application/problem+json")
    assert failed.headers["retry-after"] == "1"
    assert failed.json()["code"] == "worker_failed"
    return worker


@pytest.mark.slow
def test_an_evaluation_whose_worker_dies_gets_a_503_and_the_next_one_a_new_worker(server: ServerProcess) -> None:
    admin, exp_id, _, _ = _setup(server, "killed in flight")
    url = f"{server.url}/experiments/{exp_id}/evaluate"
    body = {"candidates": CANDIDATES}
    first = httpx.post(url, json=body, headers=admin, timeout=300)
    assert first.status_code == 200, first.text
    worker = _post_and_kill_the_worker(server, url, body, admin)

    again = httpx.post(url, json=body, headers=admin, timeout=300)
    assert again.status_code == 200, again.text
    assert again.json() == first.json()
    assert _pool_worker(server) != worker


@pytest.mark.slow
def test_a_worker_that_died_while_idle_is_replaced_before_the_next_evaluation(server: ServerProcess) -> None:
    admin, exp_id, _, _ = _setup(server, "killed while idle")
    url = f"{server.url}/experiments/{exp_id}/evaluate"
    body = {"candidates": CANDIDATES[:1]}
    first = httpx.post(url, json=body, headers=admin, timeout=300)
    assert first.status_code == 200, first.text
    worker = _pool_worker(server)
    os.kill(worker, signal.SIGKILL)
    _wait_reaped(server, worker)

    again = httpx.post(url, json=body, headers=admin, timeout=300)
    assert again.status_code == 200, again.text
    assert again.json() == first.json()
    assert _pool_worker(server) != worker


POOLED = {
    "arms": ARMS, "strategy": {"kind": "thompson"}, "oracle": {"kind": "mean"}, "seed": 1,
    "calendar": "virtual", "pooling": {"kind": "empirical_bayes"},
}


def _pooled(server: ServerProcess, name: str, players: int = 3000) -> tuple[dict[str, str], str]:
    """A pooled experiment with ``players`` players x 20 rewarded days; its refresh URL."""
    admin = {"Authorization": f"Bearer {server.admin_key}"}
    exp = httpx.post(f"{server.url}/experiments", json={"name": name, **POOLED}, headers=admin)
    assert exp.status_code == 201, exp.text
    assert server.database_url is not None
    populate(server.database_url, exp.json()["id"], players, 20, seed=3)
    return admin, f"{server.url}/experiments/{exp.json()['id']}/priors"


@pytest.mark.slow
def test_a_prior_is_computed_in_the_worker_process_as_in_the_api_process() -> None:
    cutoff = {"cutoff": "2026-06-01T00:00:00+00:00"}
    snapshots = []
    for processes in ("1", "0"):
        with ServerProcess(env={"STRIDE_WORKER_PROCESSES": processes, "STRIDE_PRIOR_REFRESH_POLL_S": "0"}) as s:
            admin, url = _pooled(s, "pooled")
            root = s.pid
            before_api = sample_processes([root]).cpu_s
            r = httpx.post(url, json=cutoff, headers=admin, timeout=300)
            assert r.status_code == 201, r.text
            api_cpu = sample_processes([root]).cpu_s - before_api
            if processes == "1":
                worker = _pool_worker(s)
                worker_cpu = sample_processes([worker]).cpu_s  # its start-up and the computation
                assert api_cpu < worker_cpu
            else:
                assert process_tree(root) == [root]
            snapshots.append(r.json())
    assert snapshots[0]["pooled"] and snapshots[0]["players"] == 3000
    assert {k: v for k, v in snapshots[0].items() if k != "created_at"} == {
        k: v for k, v in snapshots[1].items() if k != "created_at"}


@pytest.mark.slow
def test_a_refresh_whose_worker_dies_gets_a_503_and_stores_nothing(server: ServerProcess) -> None:
    admin, url = _pooled(server, "pooled, killed in flight", players=20_000)  # seconds of computation
    warm = httpx.post(f"{server.url}/experiments/{_setup(server, 'warm-up')[1]}/evaluate",
                      json={"candidates": CANDIDATES[:1]}, headers=admin, timeout=300)
    assert warm.status_code == 200, warm.text  # the worker is up
    cutoff = {"cutoff": "2026-06-01T00:00:00+00:00"}
    worker = _post_and_kill_the_worker(server, url, cutoff, admin)
    listed = httpx.get(url, headers=admin, timeout=30)
    assert listed.status_code == 200 and listed.json()["total"] == 0

    again = httpx.post(url, json=cutoff, headers=admin, timeout=300)
    assert again.status_code == 201, again.text
    assert again.json()["pooled"] and _pool_worker(server) != worker


def test_the_worker_processes_setting_also_reads_its_former_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STRIDE_EVALUATE_WORKERS", "0")
    assert Settings().worker_processes == 0
    monkeypatch.setenv("STRIDE_WORKER_PROCESSES", "3")  # the current name wins
    assert Settings().worker_processes == 3
    assert Settings(worker_processes=2).worker_processes == 2
