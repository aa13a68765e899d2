"""Schemathesis with all four phases (stateful on), positive and negative data, on
both databases: zero server errors, every non-2xx is problem+json, every response matches the
schema. Five examples per operation here (every phase still runs: about 1,900 cases over both
keys); the full run (200+ examples per operation) is scripts/reliability/run_full.sh."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.harness.backends import Backend
from sim.harness.fuzz import run_schemathesis

pytest.importorskip("schemathesis")


@pytest.mark.slow
def test_schemathesis_finds_nothing(backend: Backend, tmp_path: Path) -> None:
    r = run_schemathesis(backend.url, tmp_path, max_examples=5)
    for scope in ("client", "admin"):
        s = r[scope]
        assert s["exit_code"] == 0, s["report_tail"]
        assert s["unique_failures"] == 0
        assert s["operations_tested"] and s["operations_tested"] >= (5 if scope == "client" else 9), s
        assert s["test_cases"] and s["test_cases"] > 100, s
    assert r["server_log_5xx"] == 0
