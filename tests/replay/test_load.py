"""The load generator against real uvicorn processes on loopback: a short ramp with the generator
in its own process, a sustained phase with no errors, and shedding at overload."""

from __future__ import annotations

import asyncio
import os
import time
from collections.abc import Iterator

import pytest

from sim.harness.postgres import temporary_database
from sim.harness.server import ServerProcess
from sim.load import LoadOptions, LoadWorker, run_load
from sim.replay.client import StrideClient
from sim.replay.runner import experiment_body

SHORT = dict(duration=1.5, step_duration=0.5, start_rate=20, max_rate=45, ramp_factor=1.5, refine=1,
             players=40, connections=16, timeout=5, warmup=0.2, progress=False)


# These tests check the generator, not the shedder: with the lag shedder on, a stall of a busy
# shared machine turns answers into 503s (test_overload_... tests shedding on its own server).
NO_LAG_SHEDDING = {"STRIDE_SHED_LAG_MS": "0"}


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with ServerProcess(env=NO_LAG_SHEDDING) as s:
        yield s


@pytest.mark.slow
def test_short_ramp_with_a_generator_process_reports_ceiling_resources_and_overload(server: ServerProcess) -> None:
    o = LoadOptions(**SHORT, overload=(2.0,), generators=1)  # type: ignore[arg-type]
    doc = asyncio.run(run_load(server.url, server.admin_key, o, server.root_pid))
    s = doc["summary"]
    assert s["ceiling_cycles_per_s"] > 0 and doc["ramp"] and all("keeps_up" in step for step in doc["ramp"])
    step = s["ceiling_step"]
    assert step["server_cpu_percent"] > 0 and step["generator_cpu_percent"] > 0
    assert {"achieved_cycles_per_s", "cycle_p99_ms", "machine_busy_percent", "generator_send_lag_p99_ms",
            "generator_limited"} <= step.keys()
    gen = s["generator"]
    assert gen["processes"] == 1 and gen["cpu_percent"] > 0 and gen["connections_opened"] >= 1
    assert s["sustained_errors"] == 0 and s["sustained_problems"] == {}
    for kind in ("next_arm", "reward", "cycle"):
        lat = s["sustained_latency_ms"][kind]
        assert lat["n"] > 0 and 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert s["server"]["rss_mb_first"] > 10 and s["server"]["samples"] >= 2
    (over,) = s["overload"]
    assert over["multiple"] == 2.0 and over["offered_cycles_per_s"] == pytest.approx(2 * s["ceiling_cycles_per_s"],
                                                                                       abs=0.2)
    assert over["answers"] > 0 and {"shed_503", "shed_429", "shed_latency_ms", "timeouts",
                                    "client_queue_timeouts", "answered_2xx"} <= over.keys()


async def _client_key(url: str, admin_key: str) -> str:
    from sim.load.phases import experiment_config

    async with StrideClient(url, key=admin_key, concurrency=2) as admin:
        exp = await admin.create_experiment(experiment_body(f"t{time.monotonic_ns()}", experiment_config(), seed=1))
        return await admin.create_key(int(exp["id"]), label="load-test")


def _phase(url: str, admin_key: str, o: LoadOptions, rate: float, seconds: float,
           phases: int = 1) -> list[dict]:
    async def go() -> list[dict]:
        key = await _client_key(url, admin_key)
        worker = LoadWorker(url, key, o, tag="t")
        try:
            return [await worker.run_phase(rate, seconds, time.monotonic() + 0.05, grace=5.0) for _ in range(phases)]
        finally:
            worker.close()

    return asyncio.run(go())


@pytest.mark.slow
def test_sustained_phase_in_process_has_no_errors_and_dates_keep_advancing(server: ServerProcess) -> None:
    # 10 players at 40 cycles/s: each player is visited about 4 times a second, so without the
    # schedule's guard a slow answer would let a later date overtake an earlier one.
    o = LoadOptions(players=10, connections=8, timeout=5, generators=0, progress=False)
    raws = _phase(server.url, server.admin_key, o, rate=40.0, seconds=1.0, phases=2)
    for raw in raws:
        assert raw["statuses"] == {"201": 2 * raw["scheduled"]}, raw["problems"]
        assert raw["completed"] == raw["scheduled"] == 40
        assert len(raw["lat"]["cycle"]) == 40 and raw["retired_players"] == 0


@pytest.mark.slow
def test_overload_is_shed_with_fast_problem_json_and_no_timeouts() -> None:
    # On SQLite a request runs on the event loop without yielding, so the in-flight limit never
    # trips; the lag shedder does (here at 1 ms of loop lag instead of 250).
    with ServerProcess(env={"STRIDE_MAX_INFLIGHT": "1", "STRIDE_SHED_LAG_MS": "1"}) as s:
        o = LoadOptions(players=200, connections=32, timeout=5, generators=0, progress=False)
        (raw,) = _phase(s.url, s.admin_key, o, rate=400.0, seconds=1.0)
    st = raw["statuses"]
    assert st.get("503", 0) > 0, st
    assert raw["shed_problem_json"] == st["503"] and raw["problems"]["503 overloaded"] == st["503"]
    assert not {"timeout", "client_queue_timeout", "unfinished"} & st.keys(), st
    shed = sorted(raw["shed_send"])
    assert shed[len(shed) // 2] < 0.25  # a shed answer comes back without waiting for work


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("STRIDE_TEST_POSTGRES_URL"), reason="STRIDE_TEST_POSTGRES_URL is not set")
def test_sustained_phase_on_postgres_with_two_workers_has_no_errors() -> None:
    with temporary_database(os.environ["STRIDE_TEST_POSTGRES_URL"], "stride_load") as db, ServerProcess(db, workers=2, env=NO_LAG_SHEDDING) as s:
        o = LoadOptions(players=20, connections=16, timeout=5, generators=0, progress=False)
        (raw,) = _phase(s.url, s.admin_key, o, rate=60.0, seconds=1.5)
    assert raw["statuses"] == {"201": 2 * raw["scheduled"]}, raw["problems"]
    assert raw["completed"] == raw["scheduled"]
