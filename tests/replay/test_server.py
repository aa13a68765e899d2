"""The client against a real uvicorn process on loopback, the CLI, and a short load run."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from sim.experiments import cell, simulator
from sim.harness.server import ServerProcess
from sim.load import LoadOptions, run_load
from sim.replay import cli
from sim.replay.client import StrideClient
from sim.replay.faults import Faults
from sim.replay.run import run_replay

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    with ServerProcess() as s:
        yield s


@pytest.mark.slow
def test_replay_through_a_uvicorn_process_with_non_decision_faults(server: ServerProcess) -> None:
    """Retried next-arm and duplicate rewards do not change decisions: the engine still agrees."""
    cells = [cell("ucbt", simulator("stationary"), True), cell("edecr_reg", simulator("pattern"), False)]
    assert server.url.startswith("http://127.0.0.1:")

    async def go() -> dict:
        async with StrideClient(server.url, key=server.admin_key, concurrency=8) as client:
            return await run_replay(client, cells, n_players=2, seed=9, progress=False,
                                    faults=Faults(retry=0.3, duplicate=0.3))

    doc = asyncio.run(go())
    assert doc["failures"] == []
    assert doc["equivalence"]["decisions"] == 2 * 2 * 70 and doc["equivalence"]["mismatches"] == 0
    assert doc["faults"]["exercised"]["retried_next_arm"] > 0 and doc["faults"]["exercised"]["duplicate_rewards"] > 0
    assert doc["latency_ms"]["p50"] > 0 and doc["throughput_rps"] > 0
    sample = server.sample()
    assert sample.processes >= 1 and sample.cpu_s > 0 and sample.rss_bytes > 10 * 2**20


@pytest.mark.slow
def test_server_process_stops_and_cleans_up() -> None:
    with ServerProcess() as s:
        tmp, proc = s._tmp, s.proc
        assert tmp is not None and Path(tmp, "stride.db").exists() and s.pids() == [proc.pid]  # type: ignore[union-attr]
    assert proc is not None and proc.poll() is not None
    assert not Path(tmp).exists()


@pytest.mark.slow
def test_cli_replay_starts_its_own_server_and_writes_results(tmp_path: Path) -> None:
    out = tmp_path / "out"
    env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
    proc = subprocess.run(
        [sys.executable, "-m", "sim", "replay", "--simulator", "pattern", "--strategy", "egreedy_reg", "--forced",
         "--players", "2", "--seed", "3", "--horizon", "30", "--out", str(out), "--no-progress",
         "--late-rate", "0.2", "--min-propensity", "0.05"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads((out / "results.json").read_text())
    assert {"runs", "seed", "horizon", "cells", "equivalence", "latency_ms", "throughput_rps"} <= doc.keys()
    assert doc["runs"] == 2 and doc["seed"] == 3 and doc["horizon"] == 30
    (row,) = doc["cells"]
    assert {k: row[k] for k in ("simulator", "forced", "strategy")} == {
        "simulator": "pattern", "forced": True, "strategy": "egreedy_reg"}
    assert row["config"]["strategy"] == {"kind": "egreedy", "epsilon": 0.03}  # Table 5, pattern
    assert row["config"]["oracle"]["kind"] == "regression" and row["config"]["forced_pulls"] == 4
    assert row["config"]["min_propensity"] == 0.05
    assert {"overall", "overall_se", "last7", "last7_se"} <= row.keys()
    assert doc["equivalence"] is None and doc["core_check"]["mismatches"] == 0  # late rewards: core check only
    assert doc["faults"]["exercised"]["late_rewards"] > 0
    assert doc["server"]["self_started"] is True and "started a server" in proc.stderr


def test_cli_fails_loudly_on_a_history_difference(server: ServerProcess, tmp_path: Path, monkeypatch,
                                                  capsys) -> None:
    import sim.replay.runner as runner

    async def lying_read_back(client, result, key):
        return ["player 0 day 3: stored != sent (stored, sent): {'steps': (1, 2)}"]

    monkeypatch.setattr(runner, "read_back", lying_read_back)
    rc = cli.main(["replay", "--url", server.url, "--admin-key", server.admin_key, "--simulator", "stationary",
                   "--strategy", "ucb1", "--players", "1", "--horizon", "5", "--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "REPLAY FAILED" in err and "player 0 day 3" in err
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["failures"] and "error" in doc["cells"][0]


def test_cli_refuses_a_floor_above_one_over_k(tmp_path: Path, capsys) -> None:
    rc = cli.main(["replay", "--min-propensity", "0.4", "--players", "1", "--out", str(tmp_path), "--no-progress"])
    assert rc == 2 and "min_propensity" in capsys.readouterr().err and not (tmp_path / "results.json").exists()


def test_cli_reports_a_wrong_admin_key_as_a_failure(server: ServerProcess, tmp_path: Path, capsys) -> None:
    rc = cli.main(["replay", "--url", server.url, "--admin-key", "wrong", "--players", "1",
                   "--out", str(tmp_path), "--no-progress"])
    assert rc == 1 and "401" in capsys.readouterr().err


@pytest.mark.slow
def test_short_load_run_reports_ceiling_latency_and_server_resources(server: ServerProcess) -> None:
    options = LoadOptions(duration=1.0, step_duration=0.5, start_rate=20, max_rate=30, ramp_factor=1.5,
                          overload=1.5, players=50, connections=16, timeout=5, warmup=0.2, progress=False)
    doc = asyncio.run(run_load(server.url, server.admin_key, options, server.root_pid))
    s = doc["summary"]
    assert s["ceiling_cycles_per_s"] > 0 and len(doc["ramp"]) >= 1
    assert doc["sustained"]["scheduled"] >= 5
    assert doc["sustained"]["offered_rate"] == pytest.approx(0.5 * s["ceiling_cycles_per_s"], abs=0.1)
    assert s["sustained_latency_ms"]["next_arm"]["p99"] > 0
    assert s["server"]["cpu_percent"] > 0 and s["server"]["rss_mb_max"] > 10
    assert {"zero_errors_at_sustained", "p99_le_25ms_at_sustained", "memory_flat"} <= set(s["targets"])
    (over,) = s["overload"]
    assert over["multiple"] == 1.5 and over["offered_cycles_per_s"] > s["ceiling_cycles_per_s"]
