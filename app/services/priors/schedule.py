"""The schedule: the background task that makes the snapshot of every scheduled experiment's
current period (``PriorScheduler``)."""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
from collections.abc import Callable

from sqlalchemy import Connection

from app.db import Database
from app.metrics import Metrics
from app.repositories import experiments as experiments_repo
from app.repositories import priors as repo
from app.services.experiments import CompiledVersion, VersionCache
from app.services.priors.compute import PriorComputer
from app.services.priors.periods import scheduled_period
from app.services.priors.snapshots import refresh

__all__ = ["PriorScheduler"]

log = logging.getLogger("stride.priors")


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
