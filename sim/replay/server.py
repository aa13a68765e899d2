"""A Stride server in a subprocess on a free loopback port, and its CPU and memory from /proc.

``ServerProcess`` migrates the database to head once (in a subprocess, before any worker starts,
so that several workers never race on the migrations), then runs
``uvicorn app.main:app --host 127.0.0.1 --port <free> --workers <n>`` with start-up migrations
off, and waits until ``GET /readyz`` answers 200. Without a database URL it uses SQLite in a
temporary folder that it removes afterwards. ``temporary_postgres`` creates a fresh, uniquely
named PostgreSQL database and drops it afterwards.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

import httpx

__all__ = [
    "ProcSample",
    "ServerError",
    "ServerProcess",
    "free_port",
    "process_tree",
    "sample_processes",
    "temporary_postgres",
]

ROOT = Path(__file__).resolve().parents[2]
_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


class ServerError(RuntimeError):
    pass


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class ProcSample:
    """CPU seconds (user + system) and resident memory (bytes) summed over some processes."""

    at: float
    cpu_s: float
    rss_bytes: int
    processes: int


def _children(pid: int) -> list[int]:
    out: list[int] = []
    task_dir = Path(f"/proc/{pid}/task")
    try:
        for task in task_dir.iterdir():
            with contextlib.suppress(OSError):
                out += [int(c) for c in (task / "children").read_text().split()]
    except OSError:
        pass
    return out


def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (from /proc/<pid>/task/*/children)."""
    seen, todo = [], [pid]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.append(p)
        todo += _children(p)
    return seen


def sample_processes(pids: list[int]) -> ProcSample:
    """Sum of utime + stime and of RSS over ``pids`` (processes that ended are left out)."""
    cpu = 0.0
    rss = 0
    alive = 0
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            statm = Path(f"/proc/{pid}/statm").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # the name may contain spaces
        cpu += (int(fields[11]) + int(fields[12])) / _CLK_TCK
        rss += int(statm.split()[1]) * _PAGE
        alive += 1
    return ProcSample(time.monotonic(), cpu, rss, alive)


class ServerProcess:
    """A uvicorn process serving ``app.main:app`` on loopback; use as a context manager."""

    def __init__(
        self,
        database_url: str | None = None,
        *,
        workers: int = 1,
        admin_key: str | None = None,
        host: str = "127.0.0.1",
        port: int | None = None,
        env: dict[str, str] | None = None,
        startup_timeout: float = 60.0,
    ) -> None:
        if host not in ("127.0.0.1", "::1", "localhost"):
            raise ValueError("the replay and load tools only start servers on loopback")
        self.database_url = database_url
        self.workers = workers
        self.admin_key = admin_key or "sta_" + secrets.token_hex(6) + "_" + secrets.token_urlsafe(24)
        self.host = host
        self.port = port
        self.extra_env = env or {}
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen[bytes] | None = None
        self._tmp: str | None = None
        self._log: Path | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def backend(self) -> str:
        assert self.database_url is not None
        return self.database_url.split(":", 1)[0].split("+", 1)[0]

    def _env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
        env.update(
            STRIDE_DATABASE_URL=self.database_url or "",
            STRIDE_ADMIN_KEY=self.admin_key,
            STRIDE_MIGRATE_ON_STARTUP="false",
            STRIDE_DATA_DIR=str(Path(self._tmp or tempfile.gettempdir()) / "data"),
            PYTHONPATH=str(ROOT) + os.pathsep + env.get("PYTHONPATH", ""),
        )
        env.update(self.extra_env)
        return env

    def start(self) -> ServerProcess:
        self._tmp = tempfile.mkdtemp(prefix="stride-server-")
        if self.database_url is None:
            self.database_url = f"sqlite:///{self._tmp}/stride.db"
        self._log = Path(self._tmp) / "server.log"
        env = self._env()
        migrate = subprocess.run(
            [sys.executable, "-c", "import os; from app.db.migrate import upgrade_head; "
             "upgrade_head(os.environ['STRIDE_DATABASE_URL'])"],
            env=env, cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
        )
        if migrate.returncode != 0:
            self._cleanup()
            raise ServerError(f"migrations failed:\n{migrate.stderr[-4000:]}")
        if self.port is None:
            self.port = free_port(self.host)
        cmd = [
            sys.executable, "-m", "uvicorn", "app.main:app", "--host", self.host, "--port", str(self.port),
            "--workers", str(self.workers), "--no-access-log", "--log-level", "warning",
            "--timeout-graceful-shutdown", "5",
        ]
        with open(self._log, "wb") as log:
            self.proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        deadline = time.monotonic() + self.startup_timeout
        with httpx.Client(timeout=2.0) as http:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    log_text = self.log_tail()
                    self.stop()
                    raise ServerError(f"server exited with {self.proc.returncode} at start-up:\n{log_text}")
                try:
                    if http.get(self.url + "/readyz").status_code == 200:
                        return self
                except httpx.HTTPError:
                    pass
                time.sleep(0.1)
        log_text = self.log_tail()
        self.stop()
        raise ServerError(f"server not ready after {self.startup_timeout:.0f} s:\n{log_text}")

    def log_tail(self, chars: int = 4000) -> str:
        try:
            return self._log.read_text(errors="replace")[-chars:] if self._log else ""
        except OSError:
            return ""

    @property
    def root_pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def pids(self) -> list[int]:
        return process_tree(self.proc.pid) if self.proc is not None and self.proc.poll() is None else []

    def sample(self) -> ProcSample:
        return sample_processes(self.pids())

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            # The server runs in its own session: signal its group (the workers) by its own pid.
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


@contextlib.contextmanager
def temporary_postgres(admin_url: str = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres") -> Iterator[str]:
    """A fresh database ``stride_load_<random>`` on the server of ``admin_url``; dropped afterwards."""
    import psycopg

    name = "stride_load_" + secrets.token_hex(4)
    plain = admin_url.replace("postgresql+psycopg://", "postgresql://", 1)
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    base = admin_url.rsplit("/", 1)[0]
    try:
        yield f"{base}/{name}"
    finally:
        with psycopg.connect(plain, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
