"""Reading and writing a migrated database directly, for the migration tests: each call opens a
short-lived engine on the URL and disposes it."""

from __future__ import annotations

from typing import Any

from sqlalchemy import create_engine, inspect, text


def execute(url: str, statements: list[tuple[str, dict[str, Any]]]) -> None:
    """Run the statements, in order, in one transaction."""
    engine = create_engine(url)
    try:
        with engine.begin() as conn:
            for sql, params in statements:
                conn.execute(text(sql), params)
    finally:
        engine.dispose()


def rows(url: str, sql: str) -> list[tuple[Any, ...]]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(text(sql))]
    finally:
        engine.dispose()


def columns(url: str, table: str) -> set[str]:
    engine = create_engine(url)
    try:
        return {c["name"] for c in inspect(engine).get_columns(table)}
    finally:
        engine.dispose()


def tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()
