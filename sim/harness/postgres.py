"""Temporary PostgreSQL databases for tools and tests, and a private throw-away cluster.

``temporary_database`` creates a uniquely named database (optionally a copy of a template) on
the server of a SQLAlchemy URL and drops it afterwards; ``create_database``/``drop_database``
are its two halves for callers that manage the lifetime themselves. ``unavailable`` says why a
server cannot be used (None when it can). ``PrivateCluster`` runs its own PostgreSQL 15 in a temp
folder, for tests that stop the database without touching the shared server.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "DEFAULT_URL",
    "PrivateCluster",
    "conninfo",
    "create_database",
    "drop_database",
    "env_url",
    "temporary_database",
    "unavailable",
]

# The local server the tools use unless told otherwise (STRIDE_TEST_POSTGRES_URL in the tests).
DEFAULT_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
PG_BIN = Path("/usr/lib/postgresql/15/bin")


def env_url() -> str | None:
    """The PostgreSQL server of the tests (STRIDE_TEST_POSTGRES_URL), None if unset."""
    return os.environ.get("STRIDE_TEST_POSTGRES_URL")


def conninfo(url: str, database: str | None = None) -> str:
    """libpq connection string of a SQLAlchemy URL (optionally for another database on it)."""
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(url)
    return psycopg.conninfo.make_conninfo(
        host=u.host or "127.0.0.1",
        port=u.port or 5432,
        user=u.username or "postgres",
        password=u.password or None,
        dbname=database or u.database or "postgres",
    )


def _execute(url: str, sql: str) -> None:
    import psycopg

    with psycopg.connect(conninfo(url), autocommit=True, connect_timeout=5) as conn:
        conn.execute(sql)  # type: ignore[arg-type]


def unavailable(url: str | None = None) -> str | None:
    """None if a server answers at ``url`` (default STRIDE_TEST_POSTGRES_URL), else the reason."""
    url = url or env_url()
    if not url:
        return "STRIDE_TEST_POSTGRES_URL is not set"
    try:
        _execute(url, "SELECT 1")
    except Exception as exc:  # any failure to reach it means: not usable, with the reason
        from sqlalchemy.engine import make_url

        return f"PostgreSQL at {make_url(url).render_as_string(hide_password=True)} is not reachable: {exc!r}"
    return None


def create_database(url: str, prefix: str, template: str | None = None) -> str:
    """A new database ``<prefix>_<random>`` (a copy of ``template`` if given) on the server of
    ``url`` (connecting to ``url``'s own database); returns its URL."""
    from sqlalchemy.engine import make_url

    name = f"{prefix}_{uuid.uuid4().hex[:10]}".lower()
    _execute(url, f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{template}"' if template else ""))
    return make_url(url).set(database=name).render_as_string(hide_password=False)


def drop_database(url: str, name: str) -> None:
    """Drop database ``name`` on the server of ``url`` (its sessions are ended first)."""
    _execute(url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@contextlib.contextmanager
def temporary_database(url: str, prefix: str = "stride_tmp", template: str | None = None) -> Iterator[str]:
    """``create_database`` now, ``drop_database`` afterwards; yields the new database's URL."""
    from sqlalchemy.engine import make_url

    db_url = create_database(url, prefix, template)
    try:
        yield db_url
    finally:
        drop_database(url, make_url(db_url).database or "")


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
