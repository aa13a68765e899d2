"""CPU-heavy work in worker processes, outside the API process's GIL: off-policy evaluation and
the population prior's computation.

Reading an experiment's log into arrays and running the estimators, or folding every player's
history to fit a prior, is seconds of CPU work that holds the GIL: run in a thread of the API
process, it slows every other request that process serves (decisions included) whenever it
converts a page of rows or folds the histories. Here it runs in separate processes instead:
``WorkerPool`` starts a ``ProcessPoolExecutor`` lazily, on first use (``spawn`` start method: the
API process has threads, which ``fork`` would copy in an arbitrary state), with
``worker_processes`` processes. Each worker opens its own engine on the service's database once
(``_init_worker``) and runs the very functions the API process would run (``run_evaluation``:
``evaluation.load_log`` and ``evaluation.evaluate_candidates``; ``run_prior``:
``priors.compute_prior``), so the answers, their problems and limits are the same. Only the
request (a few hundred bytes) and the result cross the process boundary; service errors are
rebuilt with their code and fields (``ServiceError.__reduce__``), database errors keep their
SQLAlchemy class (so a database failure is still a 503).

A worker that dies (killed, out of memory) breaks the whole pool; the pool is then replaced: the
request it was running gets 503 ``worker_failed``, later ones a new worker (``WorkerPool._start``).

With ``worker_processes`` = 0 there is no pool: the work runs in worker threads of the API process.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import multiprocessing
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from app.db.engine import Database
from app.schemas.study import EvaluateRequest, EvaluateResponse
from app.services import evaluation, priors
from app.services.errors import Unavailable
from app.services.experiments import CompiledVersion, VersionCache
from app.settings import Settings

__all__ = ["WorkerPool", "run_evaluation", "run_prior"]

_db: Database | None = None
_versions = VersionCache()  # this worker's compiled versions (immutable, so shared by its requests)


def _worker_settings(settings: Settings) -> Settings:
    """The service's settings for a worker: one blocking connection, tested before each use (a
    round trip is nothing beside seconds of work, and a connection left stale by a database
    restart would otherwise fail the next request), no SQLite checkpointer thread (the API process
    runs that), no migrations."""
    return settings.model_copy(update={
        "db_async": False, "sqlite_checkpoint_s": 0.0, "db_pool_size": 1, "db_max_overflow": 1,
        "db_pre_ping": True, "migrate_on_startup": False,
    })


def _init_worker(settings: Settings) -> None:
    global _db
    _db = Database(settings.database_url, settings)


def _database() -> Database:
    assert _db is not None, "the worker's database is opened by the pool's initializer"
    return _db


def run_evaluation(experiment_id: int, request: EvaluateRequest, max_decisions: int) -> EvaluateResponse:
    """In a worker: read the experiment's log in one read transaction and evaluate ``request``."""
    with _database().transaction(write=False) as session:
        data = evaluation.load_log(session, _versions, experiment_id, request, max_decisions)
    return evaluation.evaluate_candidates(data, request.candidates)


def run_prior(experiment_id: int, version: int, cutoff: dt.datetime) -> priors.ComputedPrior:
    """In a worker: the prior of ``version`` from every player's history up to ``cutoff``."""
    db = _database()
    with db.transaction(write=False) as session:
        compiled = _versions.get(session, experiment_id, version)
    return priors.compute_prior(db, compiled, experiment_id, cutoff)


class WorkerPool:
    """The API process's handle on its worker processes; started on first use."""

    def __init__(self, settings: Settings) -> None:
        self.processes = settings.worker_processes
        self._settings = _worker_settings(settings)
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def _executor_now(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = ProcessPoolExecutor(
                    max_workers=self.processes, mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker, initargs=(self._settings,),
                )
            return self._executor

    def _start(self, fn: Any, args: tuple[Any, ...]) -> tuple[ProcessPoolExecutor, Future[Any]]:
        """Submit ``fn(*args)``. A pool found broken here (a worker died while idle) is replaced
        and the call submitted to the new one."""
        executor = self._executor_now()
        try:
            return executor, executor.submit(fn, *args)
        except BrokenProcessPool:
            self._discard(executor)
            executor = self._executor_now()
            return executor, executor.submit(fn, *args)

    def _failed(self, executor: ProcessPoolExecutor, what: str) -> Unavailable:
        """The worker running a call died: replace the pool, and the call's 503 (it is not run
        again by itself, since its own work may be what killed the worker)."""
        self._discard(executor)
        return Unavailable(
            f"The worker process computing the {what} stopped before answering; retry (a new "
            "worker is started).", code="worker_failed",
        )

    def _discard(self, executor: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is executor:
                self._executor = None
        executor.shutdown(wait=False, cancel_futures=True)

    async def submit(self, what: str, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` in a worker process, awaited without blocking the event loop."""
        executor, future = self._start(fn, args)
        try:
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            raise self._failed(executor, what) from None

    def call(self, what: str, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` in a worker process, waited for by the calling thread (blocking)."""
        executor, future = self._start(fn, args)
        try:
            return future.result()
        except BrokenProcessPool:
            raise self._failed(executor, what) from None

    async def evaluate(self, experiment_id: int, body: EvaluateRequest, max_decisions: int) -> EvaluateResponse:
        result: EvaluateResponse = await self.submit("evaluation", run_evaluation, experiment_id, body, max_decisions)
        return result

    def prior_computer(self) -> priors.PriorComputer | None:
        """How ``priors.refresh`` computes a prior: in a worker process; None (in the calling
        thread) without worker processes."""
        if self.processes == 0:
            return None

        def compute(compiled: CompiledVersion, experiment_id: int, cutoff: dt.datetime) -> priors.ComputedPrior:
            result: priors.ComputedPrior = self.call(
                "prior", run_prior, experiment_id, compiled.version, cutoff
            )
            return result

        return compute

    def shutdown(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
