"""Schemathesis (CLI, 4.x) against the live server's OpenAPI document: examples, coverage,
fuzzing and stateful phases, positive and negative data. Admin operations run with the admin key,
/players operations with a client key (each key can use only its own half of the API); the
analyst scope runs the experiment operations with an analyst key of the fuzzed experiment, with
the extra check that no write answers 2xx."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx

from sim.harness.api import ADMIN_KEY, LiveServer, admin_headers, create_experiment, egreedy_experiment
from sim.harness.server import ROOT

__all__ = ["STRICT_CHECKS", "run_schemathesis"]

# The checks that must pass, strictly (plus the custom problem+json check, always on).
STRICT_CHECKS = ("not_a_server_error,status_code_conformance,content_type_conformance,"
                 "response_schema_conformance,response_headers_conformance")
SCOPES = {
    "client": "^/players",
    "admin": "^/(experiments|key|healthz|readyz|metrics)",
    "analyst": "^/(experiments|key)",
}
# Extra checks per scope (custom checks of sim.harness.st_hooks).
SCOPE_CHECKS = {"analyst": ",no_write_succeeds"}


def _cli() -> str:
    return str(Path(sys.executable).with_name("schemathesis"))


def run_schemathesis(db_url: str, workdir: Path, *, max_examples: int, checks: str = STRICT_CHECKS,
                     seed: int = 1, env: dict[str, str] | None = None,
                     hooks: str = "sim.harness.st_hooks",
                     scopes: tuple[str, ...] = ("client", "admin")) -> dict[str, Any]:
    """Run the scopes; returns per scope the exit code, test cases, failures and the tail of
    the output (the failure reports), and the experiment fuzzed (``experiment_id``)."""
    checks = checks + ",problem_json_errors"  # a custom check runs only when named (schemathesis 4)
    out: dict[str, Any] = {"max_examples": max_examples, "checks": checks}
    with LiveServer(db_url, workdir / "server-fuzz.log", env=env) as server:
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            exp_id, client_key, _ = create_experiment(c, egreedy_experiment(f"fuzz-{time.time_ns()}"))
            r = c.post(f"/experiments/{exp_id}/keys", json={"role": "analyst"}, headers=admin_headers())
            assert r.status_code == 201, (r.status_code, r.text)
            keys = {"client": client_key, "admin": ADMIN_KEY, "analyst": str(r.json()["key"])}
        out["experiment_id"] = exp_id
        for scope in scopes:
            regex, key = SCOPES[scope], keys[scope]
            cmd = [_cli(), "run", server.base_url + "/openapi.json", "--include-path-regex", regex,
                   "-H", f"Authorization: Bearer {key}", "-n", str(max_examples),
                   "--checks", checks + SCOPE_CHECKS.get(scope, ""),
                   "--phases", "examples,coverage,fuzzing,stateful", "--mode", "all", "--seed", str(seed),
                   "--workers", "1", "--no-color", "--request-timeout", "30", "--suppress-health-check", "all"]
            env_run = dict(os.environ, SCHEMATHESIS_HOOKS=hooks,
                           PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, cwd=str(ROOT), env=env_run, capture_output=True, text=True, timeout=3600)
            text = proc.stdout + proc.stderr
            m = re.search(r"(\d+) generated(?:, (\d+) found (\d+) unique failures?)?", text)
            ops = re.search(r"Tested: (\d+)", text)
            stateful = re.search(r"(\S+)\s+Stateful", text)
            out[scope] = {
                "exit_code": proc.returncode,
                "test_cases": int(m.group(1)) if m else None,
                "unique_failures": int(m.group(3)) if m and m.group(3) else 0,
                "operations_tested": int(ops.group(1)) if ops else None,
                "stateful_phase": stateful.group(1) if stateful else None,
                "seconds": round(time.perf_counter() - t0, 1),
                "report_tail": text[-6000:] if proc.returncode else text[-800:],
            }
        out["server_log_5xx"] = server.log_text().count("unhandled error")
    return out
