"""The prior snapshots: making one per (experiment, config version, period) (``refresh``),
listing them (``list_snapshots``), and the latest one's prior for next-arm (``PriorCache``)."""

from __future__ import annotations

import datetime as dt
import json
import logging
import threading
import time
from dataclasses import dataclass

from sqlalchemy import Connection

from app.bandit.pooling import Prior, PriorBatch, as_batch
from app.db import Database
from app.metrics import Metrics
from app.repositories import experiments as experiments_repo
from app.repositories import priors as repo
from app.repositories.priors import SnapshotRow
from app.schemas.priors import PriorSnapshotList, PriorSnapshotOut
from app.services import audit
from app.services.audit import Actor
from app.services.errors import Conflict, Invalid, NotFound
from app.services.experiments import CompiledVersion, VersionCache
from app.services.priors.compute import PriorComputer, compute_prior
from app.services.priors.periods import manual_period

__all__ = ["PriorCache", "Refreshed", "list_snapshots", "refresh"]

log = logging.getLogger("stride.priors")


# --- the snapshots ---------------------------------------------------------------------------------


def _out(row: SnapshotRow) -> PriorSnapshotOut:
    return PriorSnapshotOut(
        id=row.id,
        experiment_id=row.experiment_id,
        config_version=row.config_version,
        period=row.period,
        cutoff=row.cutoff,
        params=None if row.params is None else json.loads(row.params),
        pooled=row.params is not None,
        players=row.players,
        observations=row.observations,
        created_at=row.created_at,
    )


@dataclass(frozen=True)
class Refreshed:
    snapshot: PriorSnapshotOut
    created: bool


def _target(session: Connection, versions: VersionCache, experiment_id: int) -> CompiledVersion:
    row = experiments_repo.get_experiment(session, experiment_id)
    if row is None:
        raise NotFound(f"no experiment {experiment_id}", code="experiment_not_found")
    compiled = versions.get(session, experiment_id, row.current_version)
    if compiled.config.pooling is None:
        raise Conflict(
            f"version {row.current_version} of experiment {experiment_id} has no pooling; "
            'set "pooling" (PATCH /experiments/{id}) to use population priors',
            code="pooling_not_configured",
        )
    return compiled


def refresh(
    db: Database,
    versions: VersionCache,
    experiment_id: int,
    now: dt.datetime,
    cutoff: dt.datetime | None = None,
    period: str | None = None,
    compiled: CompiledVersion | None = None,
    metrics: Metrics | None = None,
    compute: PriorComputer | None = None,
    actor: Actor | None = None,
) -> Refreshed:
    """Make the snapshot of ``period`` (default: a manual refresh at ``cutoff``, default now) for
    the experiment's current version, unless it exists; blocking (run it in a worker thread).

    Three short steps, each its own transaction: find the version (and an existing snapshot of
    the period), compute (a read transaction), insert (one row; a process killed before the
    commit leaves nothing). A failure leaves the previous snapshots as they are. The computation
    and the insert hold the database's process lock of the period, so of several processes
    refreshing one period only the first computes it; the others then find its snapshot.
    ``actor``: the key that asked (a manual refresh): its audit row is written in the insert's
    transaction, or, when the snapshot existed already, in a transaction of its own (changed
    false); None (the schedule): no audit row.
    """
    cutoff = now if cutoff is None else cutoff
    if cutoff > now:
        raise Invalid(
            f"the cutoff {cutoff.isoformat()} is after now ({now.isoformat()})", code="cutoff_in_future"
        )
    period = manual_period(cutoff) if period is None else period
    # One refresh of an experiment at a time in this process: concurrent requests for the same
    # period wait for the first and answer its snapshot instead of computing it again.
    trigger = "manual" if period.startswith("manual:") else "schedule"
    with _refresh_lock(db, experiment_id):
        if metrics is not None:
            metrics.prior_refreshes_running.inc()
        try:
            done = _refresh(db, versions, experiment_id, now, cutoff, period, compiled, compute, metrics, actor)
        except (NotFound, Conflict):
            raise
        except Exception:
            log.exception(
                "prior refresh of experiment %s period %s failed; decisions keep the previous snapshot",
                experiment_id, period,
            )
            if metrics is not None:
                metrics.prior_refreshes.labels(trigger, "failed").inc()
            raise
        finally:
            if metrics is not None:
                metrics.prior_refreshes_running.dec()
    if metrics is not None:
        metrics.prior_refreshes.labels(trigger, "created" if done.created else "existing").inc()
    return done


_LOCKS: dict[tuple[int, int], threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


def _refresh_lock(db: Database, experiment_id: int) -> threading.Lock:
    with _LOCKS_GUARD:
        return _LOCKS.setdefault((id(db), experiment_id), threading.Lock())


def _refresh(
    db: Database,
    versions: VersionCache,
    experiment_id: int,
    now: dt.datetime,
    cutoff: dt.datetime,
    period: str,
    compiled: CompiledVersion | None,
    compute: PriorComputer | None,
    metrics: Metrics | None,
    actor: Actor | None,
) -> Refreshed:
    with db.transaction(write=False) as session:
        if compiled is None:
            compiled = _target(session, versions, experiment_id)
        existing = repo.by_period(session, experiment_id, compiled.version, period)
    if existing is not None:
        return _existing(db, existing, now, actor)
    with db.process_lock(f"prior:{experiment_id}:{compiled.version}:{period}"):
        with db.transaction(write=False) as session:  # made by another process while this one waited?
            existing = repo.by_period(session, experiment_id, compiled.version, period)
        if existing is not None:
            return _existing(db, existing, now, actor)
        started = time.perf_counter()
        if metrics is not None:
            metrics.prior_computations.inc()
        log.info(
            "prior refresh of experiment %s version %s period %s started", experiment_id, compiled.version, period
        )
        if compute is None:
            computed = compute_prior(db, compiled, experiment_id, cutoff)
        else:
            computed = compute(compiled, experiment_id, cutoff)
        with db.transaction() as session:
            new_id = repo.insert(
                session,
                experiment_id=experiment_id,
                config_version=compiled.version,
                period=period,
                cutoff=cutoff,
                params=computed.params,
                players=computed.players,
                observations=computed.observations,
                now=now,
            )
            row = repo.get(session, new_id) if new_id is not None else repo.by_period(
                session, experiment_id, compiled.version, period
            )
            assert row is not None
            if actor is not None:
                _record(session, row, now, actor, changed=new_id is not None)
    log.info(
        "prior snapshot %s of experiment %s version %s period %s: %s (%d players, %d observations, %.2f s)%s",
        row.id, experiment_id, compiled.version, period, "pooled" if row.params else "no prior (too few data)",
        row.players, row.observations, time.perf_counter() - started, "" if new_id else "; another process won",
    )
    return Refreshed(_out(row), new_id is not None)


def _record(session: Connection, row: SnapshotRow, now: dt.datetime, actor: Actor, changed: bool) -> None:
    audit.record(
        session, actor, now, "prior.refresh", row.experiment_id, row.id, before=row.config_version,
        after=row.config_version, changed=changed, period=row.period, cutoff=row.cutoff.isoformat(),
        pooled=row.params is not None,
    )


def _existing(db: Database, row: SnapshotRow, now: dt.datetime, actor: Actor | None) -> Refreshed:
    """The snapshot of the period made already: answered (and, asked by a key, recorded)."""
    if actor is not None:
        with db.transaction() as session:
            _record(session, row, now, actor, changed=False)
    return Refreshed(_out(row), False)


def list_snapshots(
    session: Connection, experiment_id: int, version: int | None, limit: int, offset: int
) -> PriorSnapshotList:
    if experiments_repo.get_experiment(session, experiment_id) is None:
        raise NotFound(f"no experiment {experiment_id}", code="experiment_not_found")
    rows, total = repo.list_page(session, experiment_id, version, limit, offset)
    return PriorSnapshotList(items=[_out(r) for r in rows], total=total, limit=limit, offset=offset)


class PriorCache:
    """(experiment, version) -> (the latest snapshot's id, its prior ready for the policy).

    ``latest`` costs one indexed lookup of the latest id per call; the snapshot's row is read,
    parsed and turned into the core's ``PriorBatch`` only when that id differs from the cached
    one (a new snapshot). Snapshots are immutable, so an id names one prior for good.
    """

    def __init__(self, max_entries: int = 4096) -> None:
        self._entries: dict[tuple[int, int], tuple[int, PriorBatch | None]] = {}
        self._lock = threading.Lock()
        self._max = max_entries

    def latest(self, session: Connection, compiled: CompiledVersion) -> tuple[int | None, PriorBatch | None]:
        key = (compiled.experiment_id, compiled.version)
        snapshot_id = repo.latest_id(session, *key)
        if snapshot_id is None:
            return None, None
        hit = self._entries.get(key)
        if hit is not None and hit[0] == snapshot_id:
            return hit
        row = repo.get(session, snapshot_id)
        assert row is not None  # immutable and only ever deleted with the experiment
        prior = None if row.params is None else as_batch(compiled.policy.config, Prior.from_json(row.params))
        entry = (snapshot_id, prior)
        with self._lock:
            if len(self._entries) >= self._max:
                self._entries.clear()
            self._entries[key] = entry
        return entry
