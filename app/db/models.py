"""SQLAlchemy 2.0 models: the schema Alembic migrates to (never created with ``create_all``).

Players and decisions form the log a decision is computed from: a player's decisions ordered by
study day ``day`` (1-based, no gaps) with their arm and, once posted, the day's ``steps``.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Date,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "ApiKey",
    "AuditEntry",
    "Base",
    "Decision",
    "Experiment",
    "ExperimentVersion",
    "Plan",
    "Player",
    "PriorSnapshot",
    "VoidedDecision",
]

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

# 64-bit ids on PostgreSQL; SQLite only auto-increments an INTEGER PRIMARY KEY (the rowid).
BigId = BigInteger().with_variant(Integer(), "sqlite")
Timestamp = DateTime(timezone=True)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


class Experiment(Base):
    """An experiment; ``calendar`` and ``max_days_*`` (NULL: the deployment's setting) bound the
    dates next-arm accepts. They are not versioned: they do not change any decision."""

    __tablename__ = "experiments"
    __table_args__ = (CheckConstraint("calendar IN ('real', 'virtual')", name="calendar"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    current_version: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)
    updated_at: Mapped[dt.datetime] = mapped_column(Timestamp)
    calendar: Mapped[str] = mapped_column(String(16), server_default="real")
    max_days_ahead: Mapped[int | None] = mapped_column(Integer)
    max_days_behind: Mapped[int | None] = mapped_column(Integer)


class ExperimentVersion(Base):
    """One immutable configuration of an experiment (arms, strategy, oracle, forced pulls, seed)."""

    __tablename__ = "experiment_versions"

    experiment_id: Mapped[int] = mapped_column(
        BigId, ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True
    )
    version: Mapped[int] = mapped_column(Integer, primary_key=True)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)


class ApiKey(Base):
    """An API key, stored as a public prefix (to find it) and the SHA-256 of the whole key. Its
    role decides what it may call (app.api.roles); admin keys are global, manager and client
    keys belong to one experiment, an analyst key to one experiment or (NULL) to all."""

    __tablename__ = "api_keys"
    __table_args__ = (
        CheckConstraint("role IN ('admin', 'manager', 'analyst', 'client')", name="role"),
        CheckConstraint(
            "(role = 'admin' AND experiment_id IS NULL) OR role = 'analyst' "
            "OR (role IN ('manager', 'client') AND experiment_id IS NOT NULL)",
            name="scope",
        ),
    )

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    prefix: Mapped[str] = mapped_column(String(32), unique=True)
    key_hash: Mapped[str] = mapped_column(String(64))
    role: Mapped[str] = mapped_column(String(16))
    experiment_id: Mapped[int | None] = mapped_column(
        BigId, ForeignKey("experiments.id", ondelete="CASCADE"), index=True
    )
    label: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(Timestamp)
    expires_at: Mapped[dt.datetime | None] = mapped_column(Timestamp)  # NULL: never expires


class AuditEntry(Base):
    """One write to an experiment's study made with a key (not a player's own call): when, by
    which key and role, what (``action``), on which object, the config version before and after,
    and a few facts as JSON. Append only: the service inserts rows and never updates or deletes
    one; they go with their experiment only (``ON DELETE CASCADE``). ``experiment_id`` is NULL
    for a write outside any experiment (a global key made on the command line)."""

    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_experiment", "experiment_id", "id"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    at: Mapped[dt.datetime] = mapped_column(Timestamp)
    experiment_id: Mapped[int | None] = mapped_column(BigId, ForeignKey("experiments.id", ondelete="CASCADE"))
    key_id: Mapped[str] = mapped_column(String(40))
    role: Mapped[str] = mapped_column(String(16))
    action: Mapped[str] = mapped_column(String(32))
    object_id: Mapped[str | None] = mapped_column(String(64))
    version_before: Mapped[int | None] = mapped_column(Integer)
    version_after: Mapped[int | None] = mapped_column(Integer)
    changed: Mapped[bool] = mapped_column(Boolean)  # false: the request succeeded changing nothing
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON(none_as_null=True))


class Player(Base):
    __tablename__ = "players"
    __table_args__ = (UniqueConstraint("experiment_id", "external_id"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    experiment_id: Mapped[int] = mapped_column(BigId, ForeignKey("experiments.id", ondelete="CASCADE"))
    external_id: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)


class _DecisionColumns:
    """The columns a decision has, in ``decisions`` and, kept for audit, in ``voided_decisions``
    (each table declares ``player_id``, whose index differs)."""

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    day: Mapped[int] = mapped_column(Integer)
    date: Mapped[dt.date] = mapped_column(Date)
    arm_index: Mapped[int] = mapped_column(Integer)
    propensity: Mapped[float] = mapped_column(Double)
    forced: Mapped[bool] = mapped_column(Boolean)
    config_version: Mapped[int] = mapped_column(Integer)
    steps: Mapped[int | None] = mapped_column(BigInteger)
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)
    rewarded_at: Mapped[dt.datetime | None] = mapped_column(Timestamp)
    # The policy's distribution over the arms (JSON text of K floats: exact round trip) and the
    # branch that chose the arm (app.bandit.REASONS); NULL for decisions made before they were logged.
    probabilities: Mapped[list[float] | None] = mapped_column(JSON(none_as_null=True))
    reason: Mapped[str | None] = mapped_column(String(16))
    # The prior snapshot the decision was pooled with (prior_snapshots.id; NULL: none). No foreign
    # key: snapshots are immutable and never deleted apart from their experiment, and the check
    # would cost every decision's insert an index lookup.
    prior_snapshot_id: Mapped[int | None] = mapped_column(BigInteger)
    # The arm indices the decision was made among (JSON list, index order); NULL: every arm of its
    # config version.
    available_arms: Mapped[list[int] | None] = mapped_column(JSON(none_as_null=True))
    # Whether the intervention reached the player (POST .../delivery; NULL: not reported) and when
    # (the client's "at", else the time the report arrived).
    delivered: Mapped[bool | None] = mapped_column(Boolean)
    delivered_at: Mapped[dt.datetime | None] = mapped_column(Timestamp)
    # The offline plan the decision was recorded from (plans.id; NULL: decided live). No foreign key
    # on the decision (as prior_snapshot_id): plans are immutable and go only with their player.
    plan_id: Mapped[str | None] = mapped_column(String(40))
    # The day's context the decision was made in (JSON text of the validated feature -> value
    # object, docs/context.md; NULL: none sent). Later fits encode it for this decision's observation.
    context: Mapped[str | None] = mapped_column(Text)


class Decision(_DecisionColumns, Base):
    """One day's decision for a player; ``steps`` is NULL until the day's reward arrives."""

    __tablename__ = "decisions"
    __table_args__ = (
        UniqueConstraint("player_id", "day"),
        UniqueConstraint("player_id", "date"),
        CheckConstraint("day >= 1", name="day_positive"),
        CheckConstraint("steps IS NULL OR steps >= 0", name="steps_nonnegative"),
    )

    player_id: Mapped[int] = mapped_column(BigId, ForeignKey("players.id", ondelete="CASCADE"))


class VoidedDecision(_DecisionColumns, Base):
    """A decision an admin took out of its player's log (it had no reward and was the latest),
    kept for audit: every column of ``decisions`` as it was, plus when, by which admin key and why."""

    __tablename__ = "voided_decisions"

    player_id: Mapped[int] = mapped_column(
        BigId, ForeignKey("players.id", ondelete="CASCADE"), index=True
    )
    voided_at: Mapped[dt.datetime] = mapped_column(Timestamp)
    voided_by: Mapped[str] = mapped_column(String(64))
    void_reason: Mapped[str | None] = mapped_column(Text)


class Plan(Base):
    """An offline plan: a player's decisions for ``days`` dates from ``start_date`` as the policy
    would make them if no further reward arrived, computed from ``basis`` (the history it saw:
    JSON ``{"arms", "rewards", "observed"}``, as folded) at study day ``first_day`` on; immutable.
    ``entries``: per date ``{"arm", "probabilities", "reason", "forced"}``; ``available_arms`` the
    arm indices it was made among (NULL: all); ``prior_snapshot_id`` the prior it was pooled with."""

    __tablename__ = "plans"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    player_id: Mapped[int] = mapped_column(BigId, ForeignKey("players.id", ondelete="CASCADE"), index=True)
    config_version: Mapped[int] = mapped_column(Integer)
    start_date: Mapped[dt.date] = mapped_column(Date)
    days: Mapped[int] = mapped_column(Integer)
    first_day: Mapped[int] = mapped_column(Integer)
    basis: Mapped[dict[str, Any]] = mapped_column(JSON)
    entries: Mapped[list[Any]] = mapped_column(JSON)
    available_arms: Mapped[list[int] | None] = mapped_column(JSON(none_as_null=True))
    prior_snapshot_id: Mapped[int | None] = mapped_column(BigInteger)
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)


class PriorSnapshot(Base):
    """A population prior computed from the experiment's rewards logged up to ``cutoff``, for one
    config version; immutable. ``period`` names what it was made for (the schedule's period or a
    manual refresh's key): one snapshot per (experiment, version, period), decided by the UNIQUE
    constraint. ``params`` is the core's ``Prior.to_json()`` text, NULL when there were too few
    data to fit one (decisions pooled with it are unpooled)."""

    __tablename__ = "prior_snapshots"
    __table_args__ = (
        UniqueConstraint("experiment_id", "config_version", "period"),
        Index("ix_prior_snapshots_latest", "experiment_id", "config_version", "id"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    experiment_id: Mapped[int] = mapped_column(BigId, ForeignKey("experiments.id", ondelete="CASCADE"))
    config_version: Mapped[int] = mapped_column(Integer)
    period: Mapped[str] = mapped_column(String(64))
    cutoff: Mapped[dt.datetime] = mapped_column(Timestamp)
    params: Mapped[str | None] = mapped_column(Text)
    players: Mapped[int] = mapped_column(Integer)
    observations: Mapped[int] = mapped_column(BigInteger)
    created_at: Mapped[dt.datetime] = mapped_column(Timestamp)
