"""The schema exists only through Alembic: upgrade, downgrade, upgrade again, and no drift."""

from __future__ import annotations

from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import create_engine, inspect, text

from app.db.migrate import alembic_config, head_revision
from app.db.models import Base
from tests.migrations.db import tables

TABLES = {"experiments", "experiment_versions", "api_keys", "players", "decisions", "voided_decisions", "audit_log"}


def test_upgrade_downgrade_upgrade(empty_url: str) -> None:
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, "head")
    assert tables(empty_url) >= TABLES | {"alembic_version"}
    command.downgrade(cfg, "base")
    assert tables(empty_url) & TABLES == set()
    command.upgrade(cfg, "head")
    assert tables(empty_url) >= TABLES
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


def test_voided_decisions_keep_every_column_of_a_decision(empty_url: str) -> None:
    """A void copies the whole decision row: a column added to decisions needs its twin here."""
    command.upgrade(alembic_config(empty_url), "head")
    engine = create_engine(empty_url)
    insp = inspect(engine)
    decision_cols = {c["name"]: str(c["type"]) for c in insp.get_columns("decisions")}
    voided_cols = {c["name"]: str(c["type"]) for c in insp.get_columns("voided_decisions")}
    engine.dispose()
    assert decision_cols.items() <= voided_cols.items()
    assert set(voided_cols) - set(decision_cols) == {"voided_at", "voided_by", "void_reason"}


def test_date_window_migration_keeps_existing_experiments(empty_url: str) -> None:
    """Upgrading a database with experiments puts them on the real calendar with the deployment's
    limits; the downgrade drops the columns and the audit table and keeps the experiments."""
    cfg = alembic_config(empty_url)
    command.upgrade(cfg, "0001_initial")
    engine = create_engine(empty_url)
    with engine.begin() as conn:
        conn.execute(text(
            "INSERT INTO experiments (name, current_version, created_at, updated_at) "
            "VALUES ('old', 1, '2025-01-01 00:00:00+00', '2025-01-01 00:00:00+00')"
        ))
    command.upgrade(cfg, "0002_date_window_voids")
    with engine.connect() as conn:
        row = conn.execute(text("SELECT calendar, max_days_ahead, max_days_behind FROM experiments")).one()
    assert tuple(row) == ("real", None, None)
    command.downgrade(cfg, "0001_initial")
    insp = inspect(engine)
    assert "voided_decisions" not in insp.get_table_names()
    assert {c["name"] for c in insp.get_columns("experiments")} >= {"name", "current_version"}
    assert "calendar" not in {c["name"] for c in insp.get_columns("experiments")}
    with engine.connect() as conn:
        assert conn.execute(text("SELECT name FROM experiments")).scalar_one() == "old"
    engine.dispose()
