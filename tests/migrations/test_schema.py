"""The schema exists only through Alembic: upgrade, downgrade, upgrade again, and no drift."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, inspect

from app.db.migrate import alembic_config, head_revision
from app.db.models import Base

TABLES = {"experiments", "experiment_versions", "api_keys", "players", "decisions"}


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def empty_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'empty.db'}"
    return str(request.getfixturevalue("pg_empty_url"))


def _tables(url: str) -> set[str]:
    engine = create_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_upgrade_downgrade_upgrade(empty_url: str) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, "head")
    assert _tables(empty_url) >= TABLES | {"alembic_version"}
    command.downgrade(cfg, "base")
    assert _tables(empty_url) & TABLES == set()
    command.upgrade(cfg, "head")
    assert _tables(empty_url) >= TABLES
    engine = create_engine(empty_url)
    with engine.connect() as conn:
        assert MigrationContext.configure(conn).get_current_revision() == head_revision()
    engine.dispose()


def test_models_and_migrations_do_not_drift(empty_url: str) -> None:
    command.upgrade(alembic_config(empty_url), "head")
    engine = create_engine(empty_url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
        diff = compare_metadata(ctx, Base.metadata)
    engine.dispose()
    assert diff == [], diff


def test_constraint_names_follow_the_convention(empty_url: str) -> None:
    command.upgrade(alembic_config(empty_url), "head")
    engine = create_engine(empty_url)
    insp = inspect(engine)
    uniques = {u["name"] for u in insp.get_unique_constraints("decisions")}
    engine.dispose()
    assert {"uq_decisions_player_id_day", "uq_decisions_player_id_date"} <= uniques
