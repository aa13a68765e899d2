"""Experiments: create, read, list, update (a new config version), load from a file."""

from __future__ import annotations

import datetime as dt
import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError
from sqlalchemy import Connection
from sqlalchemy.exc import IntegrityError

from app.bandit import Policy
from app.repositories import experiments as repo
from app.schemas.experiments import (
    ArmOut,
    ExperimentConfig,
    ExperimentCreate,
    ExperimentList,
    ExperimentOut,
    ExperimentUpdate,
    ExperimentVersionOut,
)
from app.services import audit
from app.services.audit import Actor
from app.services.errors import Conflict, Invalid, NotFound

__all__ = [
    "CompiledVersion",
    "VersionCache",
    "create_experiment",
    "get_experiment",
    "get_version",
    "list_experiments",
    "load_experiments_file",
    "update_experiment",
    "upsert_experiment",
]

_VERSIONED = (
    "arms", "strategy", "oracle", "forced_pulls", "seed", "min_propensity", "pooling", "prior_refresh",
    "undelivered",
)
# Versioned fields that null switches off (pooling: none; prior_refresh: manual snapshots only).
_NULLABLE = ("pooling", "prior_refresh")
# The experiment's date rule (app.services.dates): its own columns, not versioned, since no
# decision depends on them; the client keys' cached principals carry them.
_DATE_RULE = ("calendar", "max_days_ahead", "max_days_behind")


@dataclass(frozen=True)
class CompiledVersion:
    """An experiment version ready to decide with; immutable, so it is cached for good."""

    experiment_id: int
    version: int
    config: ExperimentConfig
    policy: Policy
    arm_names: tuple[str, ...]


class VersionCache:
    """(experiment id, version) -> CompiledVersion, loaded from the database on a miss."""

    def __init__(self, max_entries: int = 4096) -> None:
        self._entries: OrderedDict[tuple[int, int], CompiledVersion] = OrderedDict()
        self._lock = threading.Lock()
        self._max = max_entries

    def get(self, session: Connection, experiment_id: int, version: int) -> CompiledVersion:
        key = (experiment_id, version)
        hit = self._entries.get(key)
        if hit is not None:
            return hit
        row = repo.get_version(session, experiment_id, version)
        if row is None:
            raise NotFound(f"experiment {experiment_id} has no version {version}", code="version_not_found")
        compiled = compile_version(experiment_id, version, row.config)
        with self._lock:
            self._entries[key] = compiled
            while len(self._entries) > self._max:
                self._entries.popitem(last=False)
        return compiled


def compile_version(experiment_id: int, version: int, config: dict[str, Any]) -> CompiledVersion:
    cfg = ExperimentConfig.model_validate(config)
    return CompiledVersion(
        experiment_id, version, cfg, Policy(cfg.bandit_config()), tuple(a.name for a in cfg.arms)
    )


def _arms_out(cfg: ExperimentConfig) -> list[ArmOut]:
    return [
        ArmOut(index=i, name=a.name, value=a.value, description=a.description) for i, a in enumerate(cfg.arms)
    ]


def _out(row: repo.ExperimentRow) -> ExperimentOut:
    cfg = ExperimentConfig.model_validate(row.config)
    return ExperimentOut(
        id=row.id,
        name=row.name,
        description=row.description,
        version=row.current_version,
        arms=_arms_out(cfg),
        strategy=cfg.strategy,
        oracle=cfg.oracle,
        forced_pulls=cfg.forced_pulls,
        seed=cfg.seed,
        calendar=row.calendar,  # type: ignore[arg-type]
        max_days_ahead=row.max_days_ahead,
        max_days_behind=row.max_days_behind,
        min_propensity=cfg.min_propensity,
        pooling=cfg.pooling,
        prior_refresh=cfg.prior_refresh,
        undelivered=cfg.undelivered,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _stored(cfg: ExperimentConfig) -> dict[str, Any]:
    return cfg.model_dump(mode="json")


def create_experiment(session: Connection, body: ExperimentCreate, now: dt.datetime, actor: Actor) -> ExperimentOut:
    """Create the experiment at version 1; ``actor`` made it (the audit log's row)."""
    if repo.get_experiment_by_name(session, body.name) is not None:
        raise Conflict(f"an experiment named {body.name!r} exists", code="experiment_exists")
    cfg = ExperimentConfig.model_validate(body.model_dump(include=set(_VERSIONED)))
    try:
        with session.begin_nested():
            exp_id = repo.insert_experiment(
                session, body.name, body.description, now, **body.model_dump(include=set(_DATE_RULE))
            )
    except IntegrityError:
        raise Conflict(f"an experiment named {body.name!r} exists", code="experiment_exists") from None
    repo.insert_version(session, exp_id, 1, _stored(cfg), now)
    row = repo.get_experiment(session, exp_id)
    assert row is not None
    audit.record(session, actor, now, "experiment.create", exp_id, exp_id, after=1, name=body.name)
    return _out(row)


def _require(session: Connection, experiment_id: int) -> repo.ExperimentRow:
    row = repo.get_experiment(session, experiment_id)
    if row is None:
        raise NotFound(f"no experiment {experiment_id}", code="experiment_not_found")
    return row


def get_experiment(session: Connection, experiment_id: int) -> ExperimentOut:
    return _out(_require(session, experiment_id))


def require_experiment(session: Connection, experiment_id: int) -> None:
    _require(session, experiment_id)


def current_version(session: Connection, experiment_id: int) -> int:
    return _require(session, experiment_id).current_version


def list_experiments(session: Connection, limit: int, offset: int, only: int | None = None) -> ExperimentList:
    """A page of the experiments by id; ``only``: just that one (a key of one experiment)."""
    rows, total = repo.list_experiments(session, limit, offset, only)
    return ExperimentList(items=[_out(r) for r in rows], total=total, limit=limit, offset=offset)


def get_version(session: Connection, experiment_id: int, version: int) -> ExperimentVersionOut:
    _require(session, experiment_id)
    row = repo.get_version(session, experiment_id, version)
    if row is None:
        raise NotFound(f"experiment {experiment_id} has no version {version}", code="version_not_found")
    cfg = ExperimentConfig.model_validate(row.config)
    return ExperimentVersionOut(
        experiment_id=experiment_id,
        version=version,
        arms=_arms_out(cfg),
        strategy=cfg.strategy,
        oracle=cfg.oracle,
        forced_pulls=cfg.forced_pulls,
        seed=cfg.seed,
        min_propensity=cfg.min_propensity,
        pooling=cfg.pooling,
        prior_refresh=cfg.prior_refresh,
        undelivered=cfg.undelivered,
        created_at=row.created_at,
    )


def update_experiment(
    session: Connection, experiment_id: int, body: ExperimentUpdate, now: dt.datetime, actor: Actor,
    record_unchanged: bool = True,
) -> ExperimentOut:
    """Apply the fields given; a changed config becomes version current + 1 (later decisions use
    it). ``actor`` made the change (the audit log's row: the fields given, the versions; for an
    update that changes nothing, only with ``record_unchanged``)."""
    row = _require(session, experiment_id)
    given = body.model_fields_set
    meta: dict[str, Any] = {}
    if "name" in given and body.name is not None and body.name != row.name:
        other = repo.get_experiment_by_name(session, body.name)
        if other is not None:
            raise Conflict(f"an experiment named {body.name!r} exists", code="experiment_exists")
        meta["name"] = body.name
    if "description" in given and body.description != row.description:
        meta["description"] = body.description
    if "name" in given and body.name is None:
        raise Invalid("name cannot be null", code="validation_error")
    if "calendar" in given and body.calendar is None:
        raise Invalid("calendar cannot be null", code="validation_error")
    for field in _DATE_RULE:
        if field in given and getattr(body, field) != getattr(row, field):
            meta[field] = getattr(body, field)

    old = ExperimentConfig.model_validate(row.config)
    merged = old.model_dump()
    for field in _VERSIONED:
        if field in given:
            value = getattr(body, field)
            if value is None and field not in _NULLABLE:
                raise Invalid(f"{field} cannot be null", code="validation_error")
            merged[field] = value.model_dump() if hasattr(value, "model_dump") else value
    merged["arms"] = [a.model_dump() if hasattr(a, "model_dump") else a for a in merged["arms"]]
    new = _merged_config(merged)
    if len(new.arms) < len(old.arms):
        raise Invalid(
            f"arms cannot be removed (the history refers to arms 0..{len(old.arms) - 1} by index); "
            "rename, revalue or append instead",
            code="arms_removed",
        )
    if meta:
        repo.update_metadata(session, experiment_id, meta, now)
    versioned = _stored(new) != _stored(old)
    if versioned:
        if not repo.bump_version(session, experiment_id, row.current_version, now):
            raise Conflict("the experiment was updated concurrently; retry", code="concurrent_update")
        repo.insert_version(session, experiment_id, row.current_version + 1, _stored(new), now)
    after = row.current_version + 1 if versioned else row.current_version
    changed = bool(meta) or versioned
    if changed or record_unchanged:
        audit.record(
            session, actor, now, "experiment.update", experiment_id, experiment_id, before=row.current_version,
            after=after, changed=changed, fields=sorted(given), metadata=sorted(meta),
        )
    return _out(_require(session, experiment_id))


def _merged_config(merged: dict[str, Any]) -> ExperimentConfig:
    """The updated config; one that is invalid only as a whole (e.g. a min_propensity above 1/K for
    the new number of arms) is a 422 naming the field, like a body that fails validation."""
    try:
        return ExperimentConfig.model_validate(merged)
    except ValidationError as exc:
        errors = [
            {"loc": ["body", *e["loc"]], "msg": e["msg"], "type": e["type"]}
            for e in exc.errors(include_url=False, include_input=False)
        ]
        where = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors[:5])
        raise Invalid(f"The updated config is invalid: {where}", code="validation_error", errors=errors) from None


def upsert_experiment(
    session: Connection, body: ExperimentCreate, now: dt.datetime, actor: Actor
) -> tuple[ExperimentOut, str]:
    """Create by name, or update to this config; returns the experiment and created|updated|unchanged.
    An experiment left unchanged writes no audit row (a file loaded again at every start)."""
    row = repo.get_experiment_by_name(session, body.name)
    if row is None:
        return create_experiment(session, body, now, actor), "created"
    update = ExperimentUpdate.model_validate(body.model_dump(exclude={"name"}, exclude_unset=False))
    before = row.current_version
    out = update_experiment(session, row.id, update, now, actor, record_unchanged=False)
    return out, "updated" if out.version != before else "unchanged"


_FILE_ADAPTER = TypeAdapter(list[ExperimentCreate])


def parse_experiments_file(path: Path) -> list[ExperimentCreate]:
    """A JSON or YAML file holding a list of experiments, or {"experiments": [...]}."""
    text = path.read_text()
    if path.suffix.lower() == ".json":
        data = json.loads(text)
    else:
        import yaml  # only for a YAML experiments file: a process start without one skips it

        data = yaml.safe_load(text)
    if isinstance(data, dict) and "experiments" in data:
        data = data["experiments"]
    return _FILE_ADAPTER.validate_python(data)


def load_experiments_file(
    session: Connection, path: Path, now: dt.datetime, actor: Actor
) -> list[tuple[ExperimentOut, str]]:
    return [upsert_experiment(session, body, now, actor) for body in parse_experiments_file(path)]
