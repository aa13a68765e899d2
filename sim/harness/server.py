"""A Stride server (or another ASGI app) in a uvicorn subprocess on a free loopback port.

``UvicornProcess`` runs ``python -m uvicorn <target>`` in its own session (so a signal reaches
every worker), waits until it answers, and can be stopped gracefully, killed with SIGKILL and
started again on the same port. ``ServerProcess`` is the Stride service (``app.main:app``) on a
database: without a URL, a SQLite file in a temporary folder; with ``migrate`` (the default) the
database is migrated to head once in a subprocess before any worker starts, so that several
workers never race on the migrations, and the service's start-up migrations are turned off.
Temporary PostgreSQL databases come from ``sim.harness.postgres``.

The service is started by its module path only: nothing here imports the service's code.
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
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType

import httpx

from sim.harness.procs import ProcSample, process_tree, sample_processes, status_kib

__all__ = ["ROOT", "ServerError", "ServerProcess", "UvicornProcess", "free_port", "migrate", "settings_env"]

ROOT = Path(__file__).resolve().parents[2]
LOOPBACK = ("127.0.0.1", "::1", "localhost")


class ServerError(RuntimeError):
    pass


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def clean_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment without STRIDE_* settings, the project on PYTHONPATH, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("STRIDE_")}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra or {})
    return env


def settings_env(settings: Sequence[str]) -> dict[str, str]:
    """``NAME=VALUE`` items (NAME with or without the STRIDE_ prefix) as STRIDE_* variables."""
    env: dict[str, str] = {}
    for item in settings:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"a setting is NAME=VALUE, got {item!r}")
        env["STRIDE_" + key.upper().removeprefix("STRIDE_")] = value
    return env


def migrate(database_url: str, timeout: float = 120.0) -> None:
    """Migrate ``database_url`` to head with the service's own migrations, in a subprocess."""
    code = "import sys; from app.db.migrate import upgrade_head; upgrade_head(sys.argv[1])"
    done = subprocess.run([sys.executable, "-c", code, database_url], env=clean_env(), cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout, check=False)
    if done.returncode != 0:
        raise ServerError(f"migrations failed:\n{done.stderr[-4000:]}")


class UvicornProcess:
    """``uvicorn <target>`` as a subprocess on loopback; use as a context manager, or call
    ``start`` (again after ``stop`` or ``kill``, on the same port) and ``close`` at the end.

    ``ready_path`` is polled until it answers 200 (None: until the port accepts connections).
    Output goes to ``log_path`` (appended at each start); by default a file in a temporary folder
    that ``close`` removes.
    """

    def __init__(
        self,
        target: str,
        *,
        workers: int = 1,
        host: str = "127.0.0.1",
        port: int | None = None,
        env: Mapping[str, str] | None = None,
        log_path: Path | None = None,
        log_level: str = "warning",
        access_log: bool = False,
        ready_path: str | None = "/readyz",
        uvicorn_args: Sequence[str] = ("--timeout-graceful-shutdown", "5"),
        startup_timeout: float = 60.0,
    ) -> None:
        if host not in LOOPBACK:
            raise ValueError("the tools only start servers on loopback")
        self.target, self.workers, self.host = target, workers, host
        self.port = port or free_port(host)
        self.extra_env = dict(env or {})
        self.log_level, self.access_log, self.ready_path = log_level, access_log, ready_path
        self.uvicorn_args = tuple(uvicorn_args)
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.start_seconds: list[float] = []
        self._tmp: Path | None = None
        self._log = log_path

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    base_url = url

    @property
    def workdir(self) -> Path:
        """A temporary folder of this server's files (removed by ``close``)."""
        if self._tmp is None:
            self._tmp = Path(tempfile.mkdtemp(prefix="stride-server-"))
        return self._tmp

    @property
    def log_path(self) -> Path:
        if self._log is None:
            self._log = self.workdir / "server.log"
        return self._log

    def env(self) -> dict[str, str]:
        return clean_env(self.extra_env)

    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", "uvicorn", self.target, "--host", self.host, "--port", str(self.port),
               "--workers", str(self.workers), "--log-level", self.log_level, *self.uvicorn_args]
        return cmd if self.access_log else [*cmd, "--no-access-log"]

    def prepare(self) -> None:
        """Work before a process starts (nothing here; the service migrates its database)."""

    def start(self) -> UvicornProcess:
        if self.proc is not None and self.proc.poll() is None:
            raise ServerError("already running")
        t0 = time.perf_counter()
        try:
            self.prepare()
            with open(self.log_path, "ab") as log:
                self.proc = subprocess.Popen(self.command(), env=self.env(), cwd=ROOT, stdout=log,
                                             stderr=subprocess.STDOUT, start_new_session=True)
            self.starts += 1
            self.wait_ready(self.startup_timeout)
        except BaseException:
            self.close()
            raise
        self.start_seconds.append(time.perf_counter() - t0)
        return self

    def _answers(self, http: httpx.Client) -> bool:
        if self.ready_path is None:
            with contextlib.suppress(OSError), socket.create_connection((self.host, self.port), timeout=0.5):
                return True
            return False
        try:
            return http.get(self.url + self.ready_path).status_code == 200
        except httpx.HTTPError:
            return False

    def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with httpx.Client(timeout=2.0) as http:
            while time.monotonic() < deadline:
                if self.proc is not None and self.proc.poll() is not None:
                    raise ServerError(f"{self.target} exited with {self.proc.returncode} at start-up:\n"
                                      f"{self.log_tail()}")
                if self._answers(http):
                    return
                time.sleep(0.05)
        raise ServerError(f"{self.target} not ready after {timeout:.0f} s:\n{self.log_tail()}")

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace") if self._log else ""
        except OSError:
            return ""

    def log_tail(self, chars: int = 4000) -> str:
        return self.log_text()[-chars:]

    @property
    def root_pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def pid(self) -> int:
        if self.proc is None:
            raise ServerError("not started")
        return self.proc.pid

    def pids(self) -> list[int]:
        return process_tree(self.proc.pid) if self.proc is not None and self.proc.poll() is None else []

    def sample(self) -> ProcSample:
        return sample_processes(self.pids())

    def rss_kib(self, field: str = "VmRSS") -> int:
        """Resident set size (VmRSS) or its peak so far (VmHWM) of the uvicorn process, in KiB."""
        return status_kib(self.pid, field)

    def kill(self, sig: int = signal.SIGKILL) -> None:
        """Send ``sig`` to the server's process group (its workers too) and wait for it to end."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)
        self.proc.wait(timeout=30)

    kill9 = kill

    def stop(self) -> None:
        """SIGTERM (a graceful shutdown), then SIGKILL after 15 s; the files are kept."""
        proc = self.proc
        if proc is None or proc.poll() is not None:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.kill()

    def close(self) -> None:
        """``stop``, then remove the temporary folder."""
        self.stop()
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
            if self._log is not None and not self._log.exists():
                self._log = None

    def __enter__(self) -> UvicornProcess:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class ServerProcess(UvicornProcess):
    """The Stride service (``app.main:app``) on ``database_url`` (default: SQLite in the
    temporary folder), with ``admin_key`` (default: a random one) and ``env`` (STRIDE_* settings)."""

    def __init__(
        self,
        database_url: str | None = None,
        *,
        admin_key: str | None = None,
        migrate: bool = True,
        data_dir: Path | None = None,
        **options: object,
    ) -> None:
        super().__init__("app.main:app", **options)  # type: ignore[arg-type]
        self.database_url = database_url
        self.admin_key = admin_key or "sta_" + secrets.token_hex(6) + "_" + secrets.token_urlsafe(24)
        self.migrate = migrate
        self._data_dir = data_dir
        self._migrated = False

    @property
    def backend(self) -> str:
        return (self.database_url or "sqlite").split(":", 1)[0].split("+", 1)[0]

    def prepare(self) -> None:
        if self.database_url is None:
            self.database_url = f"sqlite:///{self.workdir / 'stride.db'}"
        if self.migrate and not self._migrated:
            migrate(self.database_url)
            self._migrated = True

    def env(self) -> dict[str, str]:
        base: dict[str, str] = {
            "STRIDE_DATABASE_URL": self.database_url or "",
            "STRIDE_ADMIN_KEY": self.admin_key,
            "STRIDE_DATA_DIR": str(self._data_dir or self.workdir / "data"),
        }
        if self.migrate:
            base["STRIDE_MIGRATE_ON_STARTUP"] = "false"
        return clean_env({**base, **self.extra_env})

    def __enter__(self) -> ServerProcess:
        self.start()
        return self
