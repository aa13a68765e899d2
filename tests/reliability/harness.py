"""Shared machinery of the reliability checks: a real uvicorn server process, databases, a private
PostgreSQL cluster, and small API helpers. Used by the bounded tests (tests/reliability) and by
the full-size runs (scripts/reliability/run_full.py).

Everything talks to the service over real HTTP on loopback, through the fixed API contract only.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import os
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[2]
ADMIN_KEY = "reladmin_" + secrets.token_hex(20)  # a known key, searched for in dumps and logs
PG_BIN = Path("/usr/lib/postgresql/15/bin")
START_DATE = dt.date(2026, 1, 1)

__all__ = [
    "ADMIN_KEY",
    "ROOT",
    "START_DATE",
    "Backend",
    "PrivateCluster",
    "ServerProcess",
    "create_experiment",
    "create_pg_database",
    "drop_pg_database",
    "egreedy_experiment",
    "free_port",
    "history",
    "integrity_check",
    "is_problem",
    "pg_available",
    "sqlite_backend",
]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def is_problem(response: httpx.Response) -> bool:
    """An RFC 9457 problem: the media type, and a JSON object with status and a string code."""
    if not response.headers.get("content-type", "").startswith("application/problem+json"):
        return False
    try:
        body = response.json()
    except ValueError:
        return False
    return isinstance(body, dict) and body.get("status") == response.status_code and isinstance(body.get("code"), str)


# --- databases --------------------------------------------------------------------------------


@dataclass
class Backend:
    """A database the service runs on: its SQLAlchemy URL, and the SQLite file if any."""

    name: str
    url: str
    sqlite_path: Path | None = None
    cleanup: list[Any] = field(default_factory=list)

    def close(self) -> None:
        for fn in reversed(self.cleanup):
            with contextlib.suppress(Exception):
                fn()
        self.cleanup.clear()


def sqlite_backend(directory: Path, name: str = "stride.db", migrate: bool = True) -> Backend:
    path = directory / name
    url = f"sqlite:///{path}"
    if migrate:
        from app.db.migrate import upgrade_head

        upgrade_head(url)
    return Backend("sqlite", url, sqlite_path=path)


def pg_admin_url() -> str | None:
    return os.environ.get("STRIDE_TEST_POSTGRES_URL")


def _libpq(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://", 1)


def pg_available(url: str | None = None) -> str | None:
    """None if a server answers at ``url`` (default STRIDE_TEST_POSTGRES_URL), else the reason."""
    url = url or pg_admin_url()
    if not url:
        return "STRIDE_TEST_POSTGRES_URL is not set"
    try:
        import psycopg

        with psycopg.connect(_libpq(url), connect_timeout=3):
            return None
    except Exception as exc:  # any failure to reach it means: skip with the reason
        return f"PostgreSQL at {url} is not reachable: {exc!r}"


def create_pg_database(prefix: str, base_url: str | None = None, migrate: bool = True) -> Backend:
    """A fresh, uniquely named database on the server of ``base_url``; dropped by ``close``."""
    import psycopg
    from sqlalchemy.engine import make_url

    base_url = base_url or pg_admin_url()
    assert base_url
    name = f"{prefix}_{uuid.uuid4().hex[:10]}".lower()
    with psycopg.connect(_libpq(base_url), autocommit=True, connect_timeout=5) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    url = make_url(base_url).set(database=name).render_as_string(hide_password=False)
    backend = Backend("postgres", url)
    backend.cleanup.append(lambda: drop_pg_database(base_url, name))
    if migrate:
        from app.db.migrate import upgrade_head

        upgrade_head(url)
    return backend


def drop_pg_database(base_url: str, name: str) -> None:
    import psycopg

    with psycopg.connect(_libpq(base_url), autocommit=True, connect_timeout=5) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def integrity_check(path: Path) -> str:
    """``PRAGMA integrity_check`` of a SQLite file (recovering its WAL first, as any opener does)."""
    conn = sqlite3.connect(str(path), timeout=30)
    try:
        rows = conn.execute("PRAGMA integrity_check").fetchall()
        fk = conn.execute("PRAGMA foreign_key_check").fetchall()
    finally:
        conn.close()
    result = "; ".join(str(r[0]) for r in rows)
    if fk:
        result += f"; foreign_key_check: {len(fk)} violations"
    return result


class PrivateCluster:
    """A throw-away PostgreSQL 15 cluster in a temp dir on its own port, run as user postgres, so
    that an outage test can stop it (immediate mode) without touching the shared server."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or _free_port_from(5440)
        self.dir = Path(tempfile.mkdtemp(prefix="stride_pg_outage_"))
        self.data = self.dir / "data"
        self.log = self.dir / "postgres.log"
        shutil.chown(self.dir, "postgres", "postgres")
        self._run(PG_BIN / "initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                  "--no-sync")
        with open(self.data / "postgresql.conf", "a") as conf:
            conf.write(f"\nport = {self.port}\nlisten_addresses = '127.0.0.1'\nunix_socket_directories = '{self.dir}'\n"
                       "fsync = on\nmax_connections = 100\n")

    @staticmethod
    def available() -> str | None:
        if not (PG_BIN / "initdb").exists():
            return f"{PG_BIN}/initdb not found"
        if os.geteuid() != 0:
            return "needs root (to run a private cluster as user postgres)"
        try:
            import pwd

            pwd.getpwnam("postgres")
        except KeyError:
            return "no postgres user"
        return None

    def _run(self, *args: Any, check: bool = True) -> subprocess.CompletedProcess[str]:
        cmd = ["runuser", "-u", "postgres", "--", *map(str, args)]
        return subprocess.run(cmd, check=check, capture_output=True, text=True, timeout=120)

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def start(self) -> None:
        self._run(PG_BIN / "pg_ctl", "-D", str(self.data), "-l", str(self.log), "-w", "-t", "60", "start")
        self.wait_ready()

    def stop_immediate(self) -> None:
        self._run(PG_BIN / "pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop")

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            r = subprocess.run([str(PG_BIN / "pg_isready"), "-q", "-h", "127.0.0.1", "-p", str(self.port)])
            if r.returncode == 0:
                return
            time.sleep(0.1)
        raise TimeoutError(f"private cluster on port {self.port} not ready")

    def destroy(self) -> None:
        self._run(PG_BIN / "pg_ctl", "-D", str(self.data), "-m", "immediate", "stop", check=False)
        shutil.rmtree(self.dir, ignore_errors=True)


def _free_port_from(start: int) -> int:
    for port in range(start, start + 200):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


# --- the server process -----------------------------------------------------------------------


class ServerProcess:
    """``uvicorn app.main:app`` as a subprocess on a free loopback port; killable with SIGKILL and
    restartable on the same port and database. Its stdout and stderr go to ``log_path``."""

    def __init__(self, db_url: str, log_path: Path, env: Mapping[str, str] | None = None,
                 port: int | None = None) -> None:
        self.db_url = db_url
        self.log_path = log_path
        self.port = port or free_port()
        self.extra_env = dict(env or {})
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.start_seconds: list[float] = []

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
        env.update({
            "STRIDE_DATABASE_URL": self.db_url,
            "STRIDE_ADMIN_KEY": ADMIN_KEY,
            "STRIDE_DATA_DIR": str(self.log_path.parent / "data"),
            "PYTHONUNBUFFERED": "1",
        })
        env.update(self.extra_env)
        return env

    def start(self, timeout: float = 60.0) -> None:
        assert self.proc is None or self.proc.poll() is not None, "already running"
        t0 = time.perf_counter()
        log = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1", "--port", str(self.port),
                 "--log-level", "info"],
                cwd=str(ROOT), env=self.env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )
        finally:
            log.close()
        self.starts += 1
        self.wait_ready(timeout)
        self.start_seconds.append(time.perf_counter() - t0)

    def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}; log:\n{self.log_tail()}")
            try:
                r = httpx.get(self.base_url + "/healthz", timeout=1.0)
                if r.status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        raise TimeoutError(f"server not up in {timeout}s; log:\n{self.log_tail()}")

    def kill9(self) -> None:
        assert self.proc is not None
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.kill9()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def rss_kib(self, field: str = "VmRSS") -> int:
        """Resident set size (VmRSS) or its peak so far (VmHWM) of the server process, in KiB."""
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
        raise RuntimeError("no VmRSS")

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def log_tail(self, n: int = 60) -> str:
        return "\n".join(self.log_text().splitlines()[-n:])

    def __enter__(self) -> ServerProcess:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@contextlib.contextmanager
def running_server(db_url: str, log_path: Path, env: Mapping[str, str] | None = None) -> Iterator[ServerProcess]:
    server = ServerProcess(db_url, log_path, env)
    server.start()
    try:
        yield server
    finally:
        server.stop()


# --- API helpers ------------------------------------------------------------------------------


def egreedy_experiment(name: str, seed: int = 0, n_arms: int = 3, strategy: Mapping[str, Any] | None = None,
                       forced_pulls: int = 1) -> dict[str, Any]:
    return {
        "name": name,
        "arms": [{"name": f"arm{i}", "value": float(1000 * i)} for i in range(n_arms)],
        "strategy": dict(strategy or {"kind": "egreedy", "epsilon": 0.11}),
        "oracle": {"kind": "mean"},
        "forced_pulls": forced_pulls,
        "seed": seed,
        "calendar": "virtual",  # the harness's players start on START_DATE, whatever today is
    }


def admin_headers() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_KEY}"}


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def create_experiment(client: httpx.Client, body: Mapping[str, Any]) -> tuple[int, str, str]:
    """(experiment id, client key, key id) of a new experiment with one client key."""
    r = client.post("/experiments", json=dict(body), headers=admin_headers())
    assert r.status_code == 201, (r.status_code, r.text)
    exp_id = int(r.json()["id"])
    r = client.post(f"/experiments/{exp_id}/keys", json={}, headers=admin_headers())
    assert r.status_code == 201, (r.status_code, r.text)
    return exp_id, str(r.json()["key"]), str(r.json()["id"])


def history(client: httpx.Client, player: str, key: str, page_size: int = 100) -> list[dict[str, Any]]:
    """Every decision of ``player`` in day order, following the pages."""
    items: list[dict[str, Any]] = []
    after: int | None = None
    for _ in range(10_000):
        params: dict[str, Any] = {"limit": page_size}
        if after is not None:
            params["after_day"] = after
        r = client.get(f"/players/{player}/history", params=params, headers=bearer(key))
        assert r.status_code == 200, (r.status_code, r.text)
        page = r.json()
        items.extend(page["items"])
        after = page.get("next_after_day")
        if after is None:
            return items
    raise AssertionError("history pagination did not end")


def steps_for(seed: int, player: str, day: int) -> int:
    """A deterministic step count of (seed, player, day)."""
    import hashlib

    h = hashlib.blake2b(f"{seed}:{player}:{day}".encode(), digest_size=8).digest()
    return 2000 + int.from_bytes(h, "big") % 12000
