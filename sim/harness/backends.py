"""Databases the service runs on in the reliability runs: a SQLite file or a temporary
PostgreSQL database, migrated to head, with what it takes to remove them afterwards."""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sim.harness.postgres import create_database, drop_database, env_url
from sim.harness.server import migrate as migrate_to_head

__all__ = ["Backend", "integrity_check", "postgres_backend", "sqlite_backend"]


@dataclass
class Backend:
    """A database the service runs on: its SQLAlchemy URL, and the SQLite file if any."""

    name: str
    url: str
    sqlite_path: Path | None = None
    cleanup: list[Callable[[], object]] = field(default_factory=list)

    def close(self) -> None:
        for fn in reversed(self.cleanup):
            with contextlib.suppress(Exception):
                fn()
        self.cleanup.clear()


def sqlite_backend(directory: Path, name: str = "stride.db", migrate: bool = True) -> Backend:
    path = directory / name
    url = f"sqlite:///{path}"
    if migrate:
        migrate_to_head(url)
    return Backend("sqlite", url, sqlite_path=path)


def postgres_backend(prefix: str, base_url: str | None = None, migrate: bool = True) -> Backend:
    """A fresh, uniquely named database on the server of ``base_url`` (default
    STRIDE_TEST_POSTGRES_URL); dropped by ``close``."""
    base_url = base_url or env_url()
    if not base_url:
        raise RuntimeError("no PostgreSQL server: STRIDE_TEST_POSTGRES_URL is not set")
    url = create_database(base_url, prefix)
    backend = Backend("postgres", url)
    backend.cleanup.append(lambda: drop_database(base_url, url.rsplit("/", 1)[-1]))
    if migrate:
        try:
            migrate_to_head(url)
        except BaseException:
            backend.close()
            raise
    return backend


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
