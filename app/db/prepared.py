"""Hot-path statements: a Core statement compiled once per backend, run on the DBAPI cursor.

The per-request statements (a player's log, a new decision, a reward) are SQLAlchemy Core
statements like every other, but executing them through ``Connection.execute`` costs far more in
SQLAlchemy's execution context than on the driver's cursor, a large share of a request
(docs/benchmarks.md). ``Prepared`` keeps the
statement as the single definition and skips that layer only:

- the SQL text and parameter order come from ``stmt.compile(dialect=...)``;
- bind values and result columns go through the column types' own SQLAlchemy processors (the
  dialect implementation's ``bind_processor`` / ``result_processor``), so what is stored and read
  is exactly what Core would store and read (e.g. SQLite's ISO date strings);
- it runs on the connection of the request's transaction (``conn.connection``), so it is part of
  that transaction like any other statement.

Errors are the driver's own exceptions, wrapped into SQLAlchemy's ``DBAPIError`` hierarchy (as
``Connection.execute`` would), so the service's error handling does not change.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection
from sqlalchemy.engine import Dialect
from sqlalchemy.exc import DBAPIError
from sqlalchemy.sql.compiler import SQLCompiler
from sqlalchemy.sql.elements import ClauseElement

__all__ = ["Prepared"]

Processor = Callable[[Any], Any] | None


@dataclass(frozen=True)
class _Compiled:
    sql: str
    positional: tuple[str, ...] | None  # parameter names in order (qmark), None for named styles
    binds: tuple[tuple[str, Processor], ...]
    results: tuple[Processor, ...]


class Prepared:
    """``Prepared(stmt, column_keys=...)``; ``rows`` / ``raw_rows`` / ``rowcount(conn, params)``.

    ``column_keys``: for an INSERT whose values come with the parameters, the inserted columns
    (as ``Connection.execute(insert, params)`` would infer them).
    """

    def __init__(self, stmt: ClauseElement, column_keys: Sequence[str] | None = None) -> None:
        self.stmt = stmt
        self.column_keys = list(column_keys) if column_keys is not None else None
        self._by_dialect: dict[str, _Compiled] = {}

    def _compile(self, dialect: Dialect) -> _Compiled:
        compiled = cast(SQLCompiler, self.stmt.compile(dialect=dialect, column_keys=self.column_keys))
        binds = []
        for name, bind in compiled.binds.items():
            impl = bind.type.dialect_impl(dialect)
            binds.append((name, impl.bind_processor(dialect)))
        results = []
        # a SELECT's columns, or an INSERT/UPDATE's RETURNING columns (empty without RETURNING)
        for column in getattr(self.stmt, "exported_columns", ()):
            impl = column.type.dialect_impl(dialect)
            results.append(impl.result_processor(dialect, None))
        positional = tuple(compiled.positiontup or ()) if compiled.positional else None
        return _Compiled(compiled.string, positional, tuple(binds), tuple(results))

    def _run(self, conn: Connection, params: Mapping[str, Any]) -> Any:
        dialect = conn.dialect
        c = self._by_dialect.get(dialect.name)
        if c is None:
            c = self._by_dialect[dialect.name] = self._compile(dialect)
        values = {}
        for name, proc in c.binds:
            v = params[name]
            values[name] = proc(v) if proc is not None and v is not None else v
        args: Any = tuple(values[n] for n in c.positional) if c.positional is not None else values
        cursor = conn.connection.cursor()
        try:
            cursor.execute(c.sql, args)
        except dialect.loaded_dbapi.Error as exc:
            cursor.close()
            is_disconnect = dialect.is_disconnect(exc, conn.connection.dbapi_connection, cursor)
            if is_disconnect:
                conn.invalidate(exc)
            raise DBAPIError.instance(
                c.sql, args, exc, dialect.loaded_dbapi.Error, connection_invalidated=is_disconnect,
                dialect=dialect,
            ) from exc
        return cursor, c

    def rows(self, conn: Connection, params: Mapping[str, Any]) -> list[tuple[Any, ...]]:
        """All result rows, each value through its column type's result processor."""
        cursor, c = self._run(conn, params)
        try:
            raw = cursor.fetchall()
        finally:
            cursor.close()
        procs = [(i, p) for i, p in enumerate(c.results) if p is not None]
        if not procs:
            return [tuple(r) for r in raw]
        out = []
        for r in raw:
            values = list(r)
            for i, p in procs:
                if values[i] is not None:
                    values[i] = p(values[i])
            out.append(tuple(values))
        return out

    def raw_rows(
        self, conn: Connection, params: Mapping[str, Any]
    ) -> tuple[list[tuple[Any, ...]], tuple[Processor, ...]]:
        """The driver's rows as they come, and each column's result processor (None: as is).

        For a caller that converts only the values it reads (``rows`` converts every one).
        """
        cursor, c = self._run(conn, params)
        try:
            return cursor.fetchall(), c.results
        finally:
            cursor.close()

    def rowcount(self, conn: Connection, params: Mapping[str, Any]) -> int:
        cursor, _ = self._run(conn, params)
        try:
            return int(cursor.rowcount)
        finally:
            cursor.close()
