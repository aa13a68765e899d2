"""Migrations: the schema they build (test_schema.py, on empty SQLite and PostgreSQL databases),
every step with data present and a live server (test_live_migrations.py), and the decisions'
distribution columns and the prior snapshots with data present (test_distribution_columns.py,
test_prior_snapshots.py); the shared database helpers are in db.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.service.conftest import pg_empty_url, pg_template  # noqa: F401


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A database without any table: a new SQLite file, and a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'empty.db'}"
    return str(request.getfixturevalue("pg_empty_url"))
