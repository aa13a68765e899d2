"""The service benchmark: its bandit-CPU work is the service's decision path, its baseline runs
with the service's FastAPI settings, and a short run against real uvicorn processes reports."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import pytest

from app.main import telemetry_config
from app.repositories.players import LogRow, PlayerLog
from app.services.experiments import compile_version
from app.services.players import compute_decision
from sim.bench import cli
from sim.bench.bandit_cpu import ARMS, CONTEXT_CASES, PAIRS, bandit_cpu, context_cpu, decide, history
from sim.bench.baseline import TELEMETRY_OFF
from sim.harness.server import settings_env


@pytest.mark.parametrize("days", [1, 5, 70, 400])
def test_the_measured_decision_is_the_service_decision(days: int) -> None:
    from app.bandit import BanditConfig, Policy

    arms, steps = history(days)
    start = dt.date(2020, 1, 1)
    log = PlayerLog.of(LogRow(t, start + dt.timedelta(days=t - 1), arms[t - 1], steps[t - 1]) for t in range(1, days + 1))
    for strategy, oracle in PAIRS:
        body = {"arms": [{"name": n, "value": v} for n, v in zip("ABC", ARMS, strict=True)], "strategy": strategy,
                "oracle": oracle, "forced_pulls": 1, "seed": 0}
        service = compute_decision(compile_version(1, 1, body), "p", log)
        config = BanditConfig.model_validate({"arm_values": ARMS, "strategy": strategy, "oracle": oracle,
                                              "forced_pulls": 1})
        assert decide(Policy(config), 0, "p", arms, steps) == service.arm, (strategy, oracle)


def test_bandit_cpu_reports_every_pair() -> None:
    out = bandit_cpu(days=50, calls=3)
    assert set(out) == {f"{s['kind']}+{o['kind']}" for s, o in PAIRS}
    assert all(0 < t["median_ms"] <= t["max_ms"] for t in out.values())


def test_context_cpu_reports_every_case() -> None:
    out = context_cpu(days=40, calls=2, runs=1)
    assert set(out) == set(CONTEXT_CASES)
    assert all(t["decide_ms"] > 0 and t["fold_decide_ms"] > 0 for t in out.values())


def test_the_baseline_has_the_service_telemetry_settings() -> None:
    assert telemetry_config(False) == TELEMETRY_OFF


def test_settings_become_stride_variables() -> None:
    assert settings_env(["MAX_QUEUE=0", "stride_shed_lag_ms=5"]) == {"STRIDE_MAX_QUEUE": "0", "STRIDE_SHED_LAG_MS": "5"}
    with pytest.raises(ValueError, match="NAME=VALUE"):
        settings_env(["MAX_QUEUE"])


@pytest.mark.slow
def test_a_short_run_on_sqlite_reports_both_sides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "bench.json"
    rc = cli.main(["--backend", "sqlite", "--seconds", "0.5", "--warmup", "0.2", "--repeat", "1", "--players", "20",
                   "--connections", "4", "--json", str(out), "--setting", "SHED_LAG_MS=0"])
    assert rc == 0
    doc = json.loads(out.read_text())
    (run,) = doc["runs"]
    assert run["backend"] == "sqlite" and run["baseline"]["rps"] > 0 and run["service"]["rps"] > 0
    assert run["service"]["errors"] == {} and run["service"]["cycles_per_s"] > 0 and run["day_reached"] >= 1
    assert doc["summary"]["sqlite"]["ratio_rps"] == pytest.approx(run["service"]["rps"] / run["baseline"]["rps"])
    assert "medians over repeats" in capsys.readouterr().out
