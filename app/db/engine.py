"""Engine and transactions for SQLite (embedded default) and PostgreSQL (psycopg 3).

PostgreSQL: requests run their unit of work on the event loop through an ``AsyncEngine`` (see
``Database.run``; ``STRIDE_DB_ASYNC``); start-up, migrations, probes and tools use the blocking
engine. Both pools are sized by the same settings.

SQLite: WAL, ``busy_timeout``, ``synchronous`` from the settings, foreign keys on. pysqlite's own
transaction handling is switched off so that SQLAlchemy's "begin" emits the ``BEGIN``: a write
transaction starts with ``BEGIN IMMEDIATE`` (it takes the write lock up front, so a transaction
that reads then writes never fails with "database is locked" half-way), and write transactions
of this process are serialised by a lock, which removes the lock back-off tails of many pooled
writers; they all use one connection kept open for them. Read transactions use a deferred
``BEGIN`` on pooled connections and run concurrently (WAL).
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import sqlite3
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from sqlalchemy import Connection, Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError

from app.settings import Settings

if TYPE_CHECKING:  # imported where a PostgreSQL engine is made: SQLite never loads it (nor greenlet)
    from sqlalchemy.ext.asyncio import AsyncEngine

__all__ = ["Database"]

_IMMEDIATE = "stride_sqlite_immediate"

T = TypeVar("T")

log = logging.getLogger("stride.db")


class Database:
    """One engine, and the per-request transaction every route runs in."""

    def __init__(self, url: str, settings: Settings) -> None:
        self.url = make_url(url)
        self.is_sqlite = self.url.get_backend_name() == "sqlite"
        self.dialect_name = self.url.get_backend_name()
        self.engine: Engine = self._make_engine(settings)
        self._write_lock = threading.Lock() if self.is_sqlite else None
        self._writer: Connection | None = None
        self._checkpointer: _Checkpointer | None = None
        self.async_engine: AsyncEngine | None = None
        if not self.is_sqlite and settings.db_async:
            # the same URL: SQLAlchemy picks psycopg's asyncio connection for an AsyncEngine
            from sqlalchemy.ext.asyncio import create_async_engine

            self.async_engine = create_async_engine(self.url, **_pool_options(settings))
        if self.is_sqlite and settings.sqlite_checkpoint_s > 0:
            assert self.url.database is not None
            self._checkpointer = _Checkpointer(
                self.url.database, settings.sqlite_checkpoint_s, settings.sqlite_busy_timeout_ms
            )

    def _make_engine(self, settings: Settings) -> Engine:
        if not self.is_sqlite:
            return create_engine(self.url, **_pool_options(settings))
        database = self.url.database
        if not database or database == ":memory:":
            raise ValueError("SQLite needs a file database (sqlite:///path/to/file.db)")
        Path(database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            self.url,
            connect_args={"check_same_thread": False, "timeout": settings.sqlite_busy_timeout_ms / 1000},
            pool_size=settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
        )
        synchronous = settings.sqlite_synchronous
        busy = settings.sqlite_busy_timeout_ms
        # With a checkpointer thread the connections never checkpoint by themselves: an automatic
        # checkpoint runs inside the COMMIT that crosses 1,000 WAL pages, with an fsync of the
        # database file, on the event loop, in front of every request waiting there (the commit
        # tail it adds: docs/benchmarks.md).
        autocheckpoint = 0 if settings.sqlite_checkpoint_s > 0 else 1000

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_connection: Any, _record: Any) -> None:
            dbapi_connection.isolation_level = None  # SQLAlchemy emits BEGIN (below), not pysqlite
            cur = dbapi_connection.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA synchronous={synchronous}")
            cur.execute(f"PRAGMA busy_timeout={int(busy)}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute(f"PRAGMA wal_autocheckpoint={autocheckpoint}")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Any) -> None:
            sql = "BEGIN IMMEDIATE" if conn.get_execution_options().get(_IMMEDIATE, False) else "BEGIN"
            # On the driver connection: skips exec_driver_sql's execution context on every request.
            try:
                conn.connection.dbapi_connection.execute(sql)
            except sqlite3.Error as exc:  # as exec_driver_sql would raise it (503 for "locked")
                raise DBAPIError.instance(sql, (), exc, sqlite3.Error, dialect=conn.dialect) from exc

        return engine

    @contextmanager
    def transaction(self, write: bool = True) -> Iterator[Connection]:
        """A connection in a transaction that commits on success and rolls back on error.

        (A Core connection rather than an ORM session: repositories run Core statements only, and
        the session's bookkeeping cost a measurable share of a request.)
        """
        if self._write_lock is not None and write:
            # SQLite writes: one at a time (the lock), on one connection kept for them, which
            # saves the pool's checkout and check-in on every request.
            with self._write_lock:
                conn = self._writer
                if conn is None or conn.closed or conn.invalidated:
                    conn = self._writer = self.engine.connect()
                    conn.execution_options(**{_IMMEDIATE: True})
                try:
                    with conn.begin():
                        yield conn
                except BaseException:
                    if conn.invalidated:  # e.g. the file went away: start afresh next time
                        conn.close()
                        self._writer = None
                    raise
            return
        with self.engine.connect() as conn, conn.begin():
            yield conn

    @contextmanager
    def process_lock(self, name: str) -> Iterator[None]:
        """Held by one caller at a time across every process on this database (blocking): work
        that several processes would otherwise all do (a scheduled prior's computation) is done
        by the first, and the others find its result once they get the lock.

        PostgreSQL: a session-level advisory lock keyed by a 64-bit hash of ``name``, on a
        connection of its own in autocommit (no transaction is held open while waiting or
        working; a process that dies releases it with its session). SQLite: an exclusive
        ``flock`` of ``<database>-locks`` beside the database file (never the database file
        itself: closing another descriptor of it would drop SQLite's own POSIX locks), one lock
        for every ``name``; a process that dies releases it with its descriptor.
        """
        if self.is_sqlite:
            assert self.url.database is not None
            fd = os.open(f"{self.url.database}-locks", os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                yield
            finally:
                os.close(fd)  # releases the flock
            return
        key = int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "big", signed=True)
        with self.engine.connect() as conn:
            conn = conn.execution_options(isolation_level="AUTOCOMMIT")
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})

    async def run(self, work: Callable[[Connection], T]) -> T:
        """PostgreSQL with ``db_async``: ``work(conn)`` in one transaction, on the event loop.

        ``work`` is the same synchronous code that ``transaction()`` runs in a worker thread:
        SQLAlchemy's ``run_sync`` runs it in a greenlet whose database calls await psycopg's
        asyncio connection, so other requests run while this one waits for the server.
        """
        assert self.async_engine is not None
        async with self.async_engine.connect() as aconn:
            return await aconn.run_sync(_in_transaction, work)

    async def dispose_async(self) -> None:
        if self.async_engine is not None:
            await self.async_engine.dispose()

    def dispose(self) -> None:
        if self._checkpointer is not None:
            self._checkpointer.stop()
        if self._write_lock is not None:
            with self._write_lock:
                if self._writer is not None:
                    self._writer.close()
                    self._writer = None
        self.engine.dispose()


def _pool_options(settings: Settings) -> dict[str, Any]:
    """PostgreSQL's pool settings, the same for the blocking and the asyncio engine."""
    return {
        "pool_size": settings.db_pool_size,
        "max_overflow": settings.db_max_overflow,
        "pool_pre_ping": settings.db_pre_ping,
    }


def _in_transaction(conn: Connection, work: Callable[[Connection], T]) -> T:
    with conn.begin():
        return work(conn)


class _Checkpointer:
    """Checkpoints a SQLite WAL from a thread of its own, every ``interval_s`` seconds.

    ``PRAGMA wal_checkpoint(PASSIVE)`` copies committed pages back into the database file without
    blocking readers or writers (the WAL then restarts from the beginning at a later write), so
    the file-system syncs of a checkpoint happen here instead of inside some request's COMMIT.
    Crash safety is unchanged: a checkpoint only moves pages that are committed in the WAL.
    """

    def __init__(self, path: str, interval_s: float, busy_timeout_ms: int) -> None:
        self.path, self.interval_s, self.busy_timeout_ms = path, interval_s, busy_timeout_ms
        self._stop = threading.Event()
        self.checkpoints = 0
        self._thread = threading.Thread(target=self._run, name="sqlite-checkpoint", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        conn: sqlite3.Connection | None = None
        while not self._stop.wait(self.interval_s):
            try:
                if conn is None:
                    if not os.path.exists(self.path):  # not migrated yet: nothing to checkpoint
                        continue
                    conn = sqlite3.connect(self.path, timeout=self.busy_timeout_ms / 1000, isolation_level=None)
                conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
                self.checkpoints += 1
            except sqlite3.Error:
                log.warning("SQLite checkpoint of %s failed; retrying", self.path, exc_info=True)
                if conn is not None:
                    conn.close()
                conn = None
        if conn is not None:
            conn.close()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
