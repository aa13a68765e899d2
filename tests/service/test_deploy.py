"""What the deployment files run, run here: the Dockerfile's command (migrations, then uvicorn),
the compose file's wiring, and scripts/run.sh with its printed curl example."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import yaml

from app.db.migrate import ROOT, head_revision
from sim.harness.server import free_port

VENV_BIN = Path(sys.executable).parent


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_") or k == "STRIDE_TEST_POSTGRES_URL"}
    env["PATH"] = f"{VENV_BIN}{os.pathsep}{env.get('PATH', '')}"
    env.update(extra)
    return env


def _wait_ready(url: str, proc: subprocess.Popen[bytes], timeout: float = 60.0) -> httpx.Response:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}")
        try:
            r = httpx.get(url, timeout=2)
            if r.status_code == 200:
                return r
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{url} not ready after {timeout}s")


@contextmanager
def _running(cmd: list[str], env: dict[str, str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            yield proc
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


def _dockerfile_cmd() -> list[str]:
    text = (ROOT / "Dockerfile").read_text()
    cmds = [line for line in text.splitlines() if line.startswith("CMD ")]
    assert len(cmds) == 1
    return json.loads(cmds[0][4:])  # type: ignore[no-any-return]


def test_dockerfile_shape() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\b", text, re.M)
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in {"root", "0"}
    cmd = " ".join(_dockerfile_cmd())
    assert "alembic upgrade head && exec uvicorn app.main:app --host 0.0.0.0" in cmd
    assert "EXPOSE 8000" in text


def test_compose_wiring() -> None:
    doc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    db, api = doc["services"]["db"], doc["services"]["api"]
    assert db["image"].startswith("postgres:15")
    assert "pg_isready" in " ".join(db["healthcheck"]["test"])
    assert api["depends_on"]["db"]["condition"] == "service_healthy"
    url = api["environment"]["STRIDE_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@db:5432/" in url
    env = db["environment"]
    assert f"{env['POSTGRES_USER']}:{env['POSTGRES_PASSWORD']}@db:5432/{env['POSTGRES_DB']}" in url
    assert "STRIDE_ADMIN_KEY" in api["environment"]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def test_container_command_migrates_and_serves(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> None:
    url = f"sqlite:///{tmp_path / 'c.db'}" if backend == "sqlite" else str(request.getfixturevalue("pg_empty_url"))
    port = free_port()
    env = _env(STRIDE_DATABASE_URL=url, STRIDE_PORT=str(port), STRIDE_ADMIN_KEY="k", STRIDE_DATA_DIR=str(tmp_path))
    with _running(_dockerfile_cmd(), env, tmp_path / "server.log") as proc:
        body = _wait_ready(f"http://127.0.0.1:{port}/readyz", proc).json()
        assert body["status"] == "ready" and body["database"] == ("sqlite" if backend == "sqlite" else "postgresql")
        r = httpx.post(
            f"http://127.0.0.1:{port}/experiments", headers={"Authorization": "Bearer k"},
            json={"name": "x", "arms": [{"name": "a", "value": 0}, {"name": "b", "value": 1}],
                  "strategy": {"kind": "ucbt"}},
        )
        assert r.status_code == 201, r.text


def test_alembic_cli_upgrade_head(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'not-yet' / 'a.db'}"  # a fresh checkout has no data/ folder
    out = subprocess.run(
        ["alembic", "upgrade", "head"], cwd=ROOT, env=_env(STRIDE_DATABASE_URL=url), capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    out = subprocess.run(
        ["alembic", "current"], cwd=ROOT, env=_env(STRIDE_DATABASE_URL=url), capture_output=True, text=True
    )
    assert f"{head_revision()} (head)" in out.stdout, out.stdout + out.stderr


@pytest.mark.slow
def test_run_sh_prints_keys_and_a_working_curl(tmp_path: Path) -> None:
    port = free_port()
    env = _env(
        STRIDE_DATABASE_URL=f"sqlite:///{tmp_path / 'data' / 'demo.db'}",  # data/ does not exist yet
        STRIDE_DATA_DIR=str(tmp_path / "data"),
        STRIDE_PORT=str(port),
    )
    log = tmp_path / "run.log"
    with _running(["bash", "scripts/run.sh"], env, log) as proc:
        _wait_ready(f"http://127.0.0.1:{port}/readyz", proc, timeout=180)
        text = log.read_text()
        admin = re.search(r"admin key \(.*\): (sta_\S+)", text)
        client = re.search(r"client key \(.*\): (stc_\S+)", text)
        assert admin and client, text
        lines = [ln.strip() for ln in text.splitlines() if ln.strip().startswith(("curl ", "DECISION="))]
        assert len(lines) == 3, text
        first = subprocess.run(["bash", "-c", lines[0]], capture_output=True, text=True, timeout=30)
        decision = json.loads(first.stdout)
        assert decision["day"] == 1 and decision["arm"]["name"] in {"A", "B", "C"}, first.stdout
        second = subprocess.run(["bash", "-c", "\n".join(lines[1:])], capture_output=True, text=True, timeout=30)
        reward = json.loads(second.stdout)
        assert reward["decision_id"] == decision["decision_id"] and reward["steps"] == 6500, second.stdout
        r = httpx.get(f"http://127.0.0.1:{port}/experiments", headers={"Authorization": f"Bearer {admin.group(1)}"})
        assert r.status_code == 200 and r.json()["items"][0]["name"] == "demo"
    # a second start keeps the admin key and the demo experiment, and issues a new client key
    port2 = free_port()
    env["STRIDE_PORT"] = str(port2)
    with _running(["bash", "scripts/run.sh"], env, tmp_path / "run2.log") as proc:
        _wait_ready(f"http://127.0.0.1:{port2}/readyz", proc, timeout=180)
        text2 = (tmp_path / "run2.log").read_text()
        assert f"): {admin.group(1)}" in text2 and client.group(1) not in text2
        assert "demo (id 1, version 1, unchanged)" in text2
