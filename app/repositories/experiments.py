"""Experiments, their config versions and API keys."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Connection, Table, bindparam, func, select, true, update

from app.db.models import ApiKey, Experiment, ExperimentVersion
from app.repositories._util import utc

__all__ = [
    "AuthRow",
    "ExperimentRow",
    "KeyRow",
    "VersionRow",
    "bump_version",
    "current_configs",
    "find_key",
    "find_key_by_hash",
    "get_experiment",
    "get_experiment_by_name",
    "get_key",
    "get_version",
    "insert_experiment",
    "insert_key",
    "insert_version",
    "list_experiments",
    "list_keys",
    "revoke_key",
    "update_metadata",
]

_exp = cast(Table, Experiment.__table__)
_ver = cast(Table, ExperimentVersion.__table__)
_key = cast(Table, ApiKey.__table__)


@dataclass(frozen=True)
class ExperimentRow:
    id: int
    name: str
    description: str | None
    current_version: int
    created_at: dt.datetime
    updated_at: dt.datetime
    config: dict[str, Any]
    calendar: str = "real"
    max_days_ahead: int | None = None
    max_days_behind: int | None = None


@dataclass(frozen=True)
class VersionRow:
    experiment_id: int
    version: int
    config: dict[str, Any]
    created_at: dt.datetime


@dataclass(frozen=True)
class KeyRow:
    id: str
    prefix: str
    key_hash: str
    role: str
    experiment_id: int | None
    label: str | None
    created_at: dt.datetime
    revoked_at: dt.datetime | None
    expires_at: dt.datetime | None = None


def _experiment_query() -> Any:
    return select(
        _exp.c.id,
        _exp.c.name,
        _exp.c.description,
        _exp.c.current_version,
        _exp.c.created_at,
        _exp.c.updated_at,
        _ver.c.config,
        _exp.c.calendar,
        _exp.c.max_days_ahead,
        _exp.c.max_days_behind,
    ).join(_ver, (_ver.c.experiment_id == _exp.c.id) & (_ver.c.version == _exp.c.current_version))


def _experiment(row: Any) -> ExperimentRow:
    return ExperimentRow(
        row.id,
        row.name,
        row.description,
        row.current_version,
        utc(row.created_at),
        utc(row.updated_at),
        row.config,  # type: ignore[arg-type]
        row.calendar,
        row.max_days_ahead,
        row.max_days_behind,
    )


def insert_experiment(
    session: Connection, name: str, description: str | None, now: dt.datetime, **dates: Any
) -> int:
    """``dates``: calendar, max_days_ahead, max_days_behind (the columns' defaults if absent)."""
    stmt = (
        _exp.insert()
        .values(name=name, description=description, current_version=1, created_at=now, updated_at=now, **dates)
        .returning(_exp.c.id)
    )
    return int(session.execute(stmt).scalar_one())


def insert_version(
    session: Connection, experiment_id: int, version: int, config: dict[str, Any], now: dt.datetime
) -> None:
    session.execute(
        _ver.insert().values(experiment_id=experiment_id, version=version, config=config, created_at=now)
    )


def get_experiment(session: Connection, experiment_id: int) -> ExperimentRow | None:
    row = session.execute(_experiment_query().where(_exp.c.id == experiment_id)).first()
    return _experiment(row) if row else None


def get_experiment_by_name(session: Connection, name: str) -> ExperimentRow | None:
    row = session.execute(_experiment_query().where(_exp.c.name == name)).first()
    return _experiment(row) if row else None


def list_experiments(
    session: Connection, limit: int, offset: int, only: int | None = None
) -> tuple[list[ExperimentRow], int]:
    """A page of experiments by id, and how many there are; ``only``: that one experiment's id."""
    where = _exp.c.id == only if only is not None else true()
    rows = session.execute(_experiment_query().where(where).order_by(_exp.c.id).limit(limit).offset(offset)).all()
    total = session.execute(select(func.count()).select_from(_exp).where(where)).scalar_one()
    return [_experiment(r) for r in rows], int(total)


def get_version(session: Connection, experiment_id: int, version: int) -> VersionRow | None:
    row = session.execute(
        select(_ver.c.config, _ver.c.created_at).where(
            (_ver.c.experiment_id == experiment_id) & (_ver.c.version == version)
        )
    ).first()
    if row is None:
        return None
    return VersionRow(experiment_id, version, row.config, utc(row.created_at))  # type: ignore[arg-type]


def current_configs(session: Connection) -> list[tuple[int, int, dict[str, Any]]]:
    """Every experiment's (id, current version, that version's stored config), by id."""
    rows = session.execute(
        select(_exp.c.id, _exp.c.current_version, _ver.c.config)
        .join(_ver, (_ver.c.experiment_id == _exp.c.id) & (_ver.c.version == _exp.c.current_version))
        .order_by(_exp.c.id)
    ).all()
    return [(int(r[0]), int(r[1]), r[2]) for r in rows]


def bump_version(session: Connection, experiment_id: int, expected: int, now: dt.datetime) -> bool:
    """Move the current version from ``expected`` to ``expected + 1``; False if it moved meanwhile."""
    result = session.execute(
        update(_exp)
        .where((_exp.c.id == experiment_id) & (_exp.c.current_version == expected))
        .values(current_version=expected + 1, updated_at=now)
    )
    return result.rowcount == 1  # type: ignore[attr-defined]


def update_metadata(session: Connection, experiment_id: int, values: dict[str, Any], now: dt.datetime) -> None:
    session.execute(update(_exp).where(_exp.c.id == experiment_id).values(**values, updated_at=now))


# --- keys ---------------------------------------------------------------------------------------

_KEY_COLUMNS = (
    _key.c.id,
    _key.c.prefix,
    _key.c.key_hash,
    _key.c.role,
    _key.c.experiment_id,
    _key.c.label,
    _key.c.created_at,
    _key.c.revoked_at,
    _key.c.expires_at,
)


def _keyrow(row: Any) -> KeyRow:
    return KeyRow(
        row.id,
        row.prefix,
        row.key_hash,
        row.role,
        row.experiment_id,
        row.label,
        utc(row.created_at),
        utc(row.revoked_at),  # type: ignore[arg-type]
        utc(row.expires_at),  # type: ignore[arg-type]
    )


def insert_key(
    session: Connection,
    *,
    key_id: str,
    prefix: str,
    key_hash: str,
    role: str,
    experiment_id: int | None,
    label: str | None,
    now: dt.datetime,
    expires_at: dt.datetime | None = None,
) -> KeyRow:
    session.execute(
        _key.insert().values(
            id=key_id,
            prefix=prefix,
            key_hash=key_hash,
            role=role,
            experiment_id=experiment_id,
            label=label,
            created_at=now,
            expires_at=expires_at,
        )
    )
    return KeyRow(key_id, prefix, key_hash, role, experiment_id, label, now, None, expires_at)


@dataclass(frozen=True)
class AuthRow:
    """What authenticating a request needs: the key, its experiment's current version and the
    experiment's date rule (creation time, calendar, day limits)."""

    id: str
    key_hash: str
    role: str
    experiment_id: int | None
    revoked: bool
    current_version: int | None
    experiment_created_at: dt.datetime | None = None
    calendar: str | None = None
    max_days_ahead: int | None = None
    max_days_behind: int | None = None
    expires_at: dt.datetime | None = None


_FIND_KEY = (
    select(
        _key.c.id,
        _key.c.key_hash,
        _key.c.role,
        _key.c.experiment_id,
        _key.c.revoked_at,
        _exp.c.current_version,
        _exp.c.created_at,
        _exp.c.calendar,
        _exp.c.max_days_ahead,
        _exp.c.max_days_behind,
        _key.c.expires_at,
    )
    .select_from(_key.outerjoin(_exp, _exp.c.id == _key.c.experiment_id))
    .where(_key.c.prefix == bindparam("prefix"))
)


def find_key(session: Connection, prefix: str) -> AuthRow | None:
    row = session.execute(_FIND_KEY, {"prefix": prefix}).first()
    if row is None:
        return None
    return AuthRow(row[0], row[1], row[2], row[3], row[4] is not None, row[5], utc(row[6]), *row[7:10], utc(row[10]))


def find_key_by_hash(session: Connection, key_hash: str) -> KeyRow | None:
    row = session.execute(select(*_KEY_COLUMNS).where(_key.c.key_hash == key_hash)).first()
    return _keyrow(row) if row else None


def get_key(session: Connection, key_id: str) -> KeyRow | None:
    row = session.execute(select(*_KEY_COLUMNS).where(_key.c.id == key_id)).first()
    return _keyrow(row) if row else None


def list_keys(session: Connection, experiment_id: int) -> list[KeyRow]:
    rows = session.execute(
        select(*_KEY_COLUMNS)
        .where(_key.c.experiment_id == experiment_id)
        .order_by(_key.c.created_at, _key.c.id)
    ).all()
    return [_keyrow(r) for r in rows]


def revoke_key(session: Connection, key_id: str, now: dt.datetime) -> bool:
    """Revoke the key unless it is revoked already; True if this call revoked it."""
    result = session.execute(
        update(_key).where((_key.c.id == key_id) & _key.c.revoked_at.is_(None)).values(revoked_at=now)
    )
    return bool(result.rowcount)
