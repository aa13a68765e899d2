"""Population priors: computing, storing and serving the experiment's prior snapshots.

A snapshot is the core's ``fit_prior`` over every player's state, each state being the core's
``Policy.fold`` of the player's decisions made up to the cut-off with the rewards logged up to it
(``rewarded_at <= cutoff``), under the experiment's config version (its oracle and pooling
parameters): the state next-arm would fold for the player at the cut-off. Only the rewarded
decisions are read (an unobserved day leaves the fold's state as it is), as four
comma-separated lists per chunk that numpy parses. Players are folded in ascending id order, a chunk of players at a time (the
memory held is one chunk's rows, not the experiment's); ``fit_prior`` is deterministic whatever
the order of the players' rows, so the same rows give the same bits on any database.

Snapshots are immutable and there is one per (experiment, config version, period): the period
is the schedule's (``daily:YYYY-MM-DD`` for ``{"daily_at_utc_hour": H}``, cut-off at that day's
H:00 UTC) or a manual refresh's (``manual:<cut-off, ISO 8601 UTC, microseconds>``). The insert is
``ON CONFLICT DO NOTHING`` on the UNIQUE constraint, so with several processes computing the
same period exactly one row is written and the others answer it; the computation itself is done
once, under the database's process lock of the period (``Database.process_lock``): the processes
that waited for it find the snapshot made. The service computes in its worker process
(``app.services.workers``), so the folding does not hold the GIL of the process serving decisions.

Next-arm decides with the latest snapshot (highest id) of the experiment's current version:
one indexed lookup of its id per decision, the parsed prior cached per (experiment, version)
and replaced when the id changes. A snapshot whose params are NULL (too few data when it was
computed) means unpooled decisions; so does no snapshot at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import Connection

from app.bandit import State
from app.bandit.pooling import Prior, PriorBatch, as_batch, fit_prior
from app.db import Database
from app.metrics import Metrics
from app.repositories import experiments as experiments_repo
from app.repositories import priors as repo
from app.repositories.priors import SnapshotRow
from app.schemas.experiments import PriorRefresh
from app.schemas.priors import PriorSnapshotList, PriorSnapshotOut
from app.services.errors import ComputationFailed, Conflict, Invalid, NotFound
from app.services.experiments import CompiledVersion, VersionCache

__all__ = [
    "PLAYERS_PER_CHUNK",
    "ComputedPrior",
    "PriorCache",
    "PriorComputer",
    "PriorScheduler",
    "Refreshed",
    "compute_prior",
    "list_snapshots",
    "manual_period",
    "refresh",
    "scheduled_period",
]

log = logging.getLogger("stride.priors")

# Players folded per chunk: the rows of about this many histories are held at once.
PLAYERS_PER_CHUNK = 5000
_PERIOD_MAX = 64


# --- periods -------------------------------------------------------------------------------------


def scheduled_period(schedule: PriorRefresh, now: dt.datetime) -> tuple[str, dt.datetime]:
    """The schedule's current period at ``now`` and its cut-off: the latest day D whose
    ``D daily_at_utc_hour:00 UTC`` is not after now; key ``daily:D``, cut-off that instant."""
    now = now.astimezone(dt.UTC)
    hour = schedule.daily_at_utc_hour
    day = now.date() if now.hour >= hour else now.date() - dt.timedelta(days=1)
    cutoff = dt.datetime(day.year, day.month, day.day, hour, tzinfo=dt.UTC)
    return f"daily:{day.isoformat()}", cutoff


def manual_period(cutoff: dt.datetime) -> str:
    """A manual refresh's key: its cut-off in UTC to the microsecond (the same cut-off, the same
    period: a retried refresh answers the snapshot already made)."""
    return "manual:" + cutoff.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


# --- the computation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ComputedPrior:
    """``params``: ``Prior.to_json()`` (None: too few data); the players whose histories were
    folded and the rewards (observations) they held."""

    params: str | None
    players: int
    observations: int


PriorComputer = Callable[[CompiledVersion, int, dt.datetime], ComputedPrior]
"""``compute(compiled, experiment_id, cutoff)``: how ``refresh`` computes a prior (default:
``compute_prior`` in the calling thread; the service passes one that runs it in a worker process,
``app.services.workers``)."""


def _concat(compiled: CompiledVersion, states: Sequence[State]) -> State:
    """The chunks' states as one batch (the batch axis is the last one of the oracle's
    ``BATCH_LAST`` entries, the first of the others)."""
    if len(states) == 1:
        return states[0]
    last: frozenset[str] = getattr(compiled.policy.oracle, "BATCH_LAST", frozenset())
    return {key: np.concatenate([s[key] for s in states], axis=-1 if key in last else 0) for key in states[0]}


def _fold_chunk(compiled: CompiledVersion, cols: repo.Chunk) -> tuple[State, int, int]:
    """The states of a chunk's players (those with a reward, ascending id) from the columns of
    their rewarded decisions (player_id, day, arm_index, steps), each placed at its player's
    row and day; the days between are unobserved, which the fold passes over unchanged, so the
    state is the player's next-arm state at the cut-off. With the chunk's players and rewards."""
    player_ids, days, arm_index, steps = cols
    _, player = np.unique(player_ids, return_inverse=True)
    n = int(player.max()) + 1
    horizon = int(days.max())
    day = days - 1
    arms = np.zeros((n, horizon), dtype=np.int64)
    rewards = np.zeros((n, horizon), dtype=np.float64)
    observed = np.zeros((n, horizon), dtype=bool)
    arms[player, day] = arm_index
    observed[player, day] = True
    rewards[player, day] = steps.astype(np.float64)
    return compiled.policy.fold(arms, rewards, observed), n, int(steps.size)


def _check_finite(text: str) -> None:
    """A prior whose JSON holds NaN or an infinity is a numerical failure, never stored."""

    def refuse(name: str) -> float:
        raise ComputationFailed(f"the fitted prior holds {name}", code="prior_computation_failed")

    def walk(value: Any) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            refuse(repr(value))
        elif isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)

    walk(json.loads(text, parse_constant=refuse))


def compute_prior(
    db: Database,
    compiled: CompiledVersion,
    experiment_id: int,
    cutoff: dt.datetime,
    players_per_chunk: int = PLAYERS_PER_CHUNK,
) -> ComputedPrior:
    """Fold every player's history up to ``cutoff`` and fit the prior (blocking: run it off the
    event loop). One read transaction (on PostgreSQL REPEATABLE READ, so every chunk sees the
    same data); database errors propagate as they are (503 at the API), a failure of the
    numbers raises ``ComputationFailed`` (500)."""
    states: list[State] = []
    players = observations = 0
    with db.engine.connect() as conn:
        if not db.is_sqlite:
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn.begin():
            ids = repo.player_ids(conn, experiment_id)
            for _, cols in repo.history_chunks(conn, ids, cutoff, players_per_chunk):
                if cols is None:
                    continue
                try:
                    state, n, seen = _fold_chunk(compiled, cols)
                except Exception as exc:  # the numbers (or a row the core cannot fold), not the database
                    raise ComputationFailed(
                        f"folding the histories failed: {type(exc).__name__}: {exc}", code="prior_computation_failed"
                    ) from exc
                states.append(state)
                players += n
                observations += seen
    if not states:
        return ComputedPrior(None, 0, 0)
    try:
        prior = fit_prior(compiled.policy.config, _concat(compiled, states))
        text = None if prior is None else prior.to_json()
    except Exception as exc:
        raise ComputationFailed(
            f"fitting the prior failed: {type(exc).__name__}: {exc}", code="prior_computation_failed"
        ) from exc
    if text is None or prior is None:
        return ComputedPrior(None, players, observations)
    _check_finite(text)
    return ComputedPrior(text, prior.players, prior.observations)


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
) -> Refreshed:
    """Make the snapshot of ``period`` (default: a manual refresh at ``cutoff``, default now) for
    the experiment's current version, unless it exists; blocking (run it in a worker thread).

    Three short steps, each its own transaction: find the version (and an existing snapshot of
    the period), compute (a read transaction), insert (one row; a process killed before the
    commit leaves nothing). A failure leaves the previous snapshots as they are. The computation
    and the insert hold the database's process lock of the period, so of several processes
    refreshing one period only the first computes it; the others then find its snapshot.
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
            done = _refresh(db, versions, experiment_id, now, cutoff, period, compiled, compute, metrics)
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
) -> Refreshed:
    with db.transaction(write=False) as session:
        if compiled is None:
            compiled = _target(session, versions, experiment_id)
        existing = repo.by_period(session, experiment_id, compiled.version, period)
    if existing is not None:
        return Refreshed(_out(existing), False)
    with db.process_lock(f"prior:{experiment_id}:{compiled.version}:{period}"):
        with db.transaction(write=False) as session:  # made by another process while this one waited?
            existing = repo.by_period(session, experiment_id, compiled.version, period)
        if existing is not None:
            return Refreshed(_out(existing), False)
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
    log.info(
        "prior snapshot %s of experiment %s version %s period %s: %s (%d players, %d observations, %.2f s)%s",
        row.id, experiment_id, compiled.version, period, "pooled" if row.params else "no prior (too few data)",
        row.players, row.observations, time.perf_counter() - started, "" if new_id else "; another process won",
    )
    return Refreshed(_out(row), new_id is not None)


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


# --- the schedule ------------------------------------------------------------------------------------


def _due(
    session: Connection, versions: VersionCache, now: dt.datetime
) -> list[tuple[CompiledVersion, str, dt.datetime]]:
    """The experiments whose current version refreshes on a schedule and has no snapshot of the
    current period yet: (version, period, cut-off)."""
    due = []
    for exp_id, version, config in experiments_repo.current_configs(session):
        if not config.get("pooling") or not config.get("prior_refresh"):
            continue
        compiled = versions.get(session, exp_id, version)
        schedule = compiled.config.prior_refresh
        if compiled.config.pooling is None or schedule is None:
            continue
        period, cutoff = scheduled_period(schedule, now)
        if repo.by_period(session, exp_id, version, period) is None:
            due.append((compiled, period, cutoff))
    return due


class PriorScheduler:
    """The in-process background task of scheduled refreshes (started in the app's lifespan).

    Every ``interval_s`` it looks for experiments whose current period has no snapshot and makes
    them one at a time from a worker thread, off the event loop (``compute``: in a worker process).
    Every process of a deployment runs one; the first to take a period's process lock computes
    it, the others find its snapshot (and the UNIQUE constraint lets exactly one row in). A
    failure (database down, a numerical failure, the worker process died) is logged and retried
    at the next tick; decisions keep the previous snapshot meanwhile.
    """

    def __init__(
        self,
        db: Database,
        versions: VersionCache,
        clock: Callable[[], dt.datetime],
        interval_s: float,
        metrics: Metrics | None = None,
        compute: PriorComputer | None = None,
    ) -> None:
        self.db, self.versions, self.clock, self.interval_s = db, versions, clock, interval_s
        self.metrics, self.compute = metrics, compute
        self._task: asyncio.Task[None] | None = None
        self._pass: asyncio.Future[int] | None = None  # the pass running in a worker thread
        self.runs = self.failures = 0

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="prior-refresh")

    async def stop(self) -> None:
        """Cancel the task, then wait for a pass already running in its worker thread: a thread
        cannot be cancelled, and the app disposes the database right after this (a connection
        the pass still held would be left open)."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._pass is not None:
            with contextlib.suppress(Exception):  # its failure is logged by the pass itself
                await self._pass
            self._pass = None

    def tick(self) -> int:
        """One pass (blocking): refresh every due experiment; how many snapshots this made."""
        now = self.clock()
        with self.db.transaction(write=False) as session:
            due = _due(session, self.versions, now)
        made = 0
        for compiled, period, cutoff in due:
            try:
                done = refresh(
                    self.db, self.versions, compiled.experiment_id, now,
                    cutoff=cutoff, period=period, compiled=compiled, metrics=self.metrics,
                    compute=self.compute,
                )
                made += done.created
            except Exception:  # logged by refresh(); retried at the next tick
                self.failures += 1
        self.runs += 1
        return made

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                self._pass = loop.run_in_executor(None, self.tick)
                await asyncio.shield(self._pass)
            except asyncio.CancelledError:
                raise
            except Exception:
                self.failures += 1
                log.warning("scheduled prior refresh pass failed; retrying in %s s", self.interval_s, exc_info=True)
            await asyncio.sleep(self.interval_s)
