"""Off-policy evaluation in worker processes, outside the API process's GIL.

Reading an experiment's log into arrays and running the estimators is seconds of CPU work that
holds the GIL: run in a thread of the API process, it stalls every other request that process
serves (decisions included) whenever it converts a page of rows or folds the histories. Here it
runs in a separate process instead: ``EvaluationPool`` starts a ``ProcessPoolExecutor`` lazily, on
the first evaluation (``spawn`` start method: the API process has threads, which ``fork`` would
copy in an arbitrary state), with ``evaluate_workers`` processes. Each worker opens its own
engine on the service's database once (``_init_worker``) and, per request, reads the log in one
read transaction and evaluates it (``run_evaluation``): the very functions the API process would
run (``evaluation.load_log``, ``evaluation.evaluate_candidates``), so the answer, its 404 / 413 /
422 problems and the decision limit are the same. Only the request (a few hundred bytes) and the
response cross the process boundary; service errors are rebuilt with their code and fields
(``ServiceError.__reduce__``). A worker that dies is replaced (``EvaluationPool.submit``): the
request it was running gets 503 ``evaluation_worker_failed``, later ones a new worker.

With ``evaluate_workers`` = 0 the evaluation runs in a worker thread of the API process.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from app.db.engine import Database
from app.schemas.study import EvaluateRequest, EvaluateResponse
from app.services import evaluation
from app.services.errors import Unavailable
from app.services.experiments import VersionCache
from app.settings import Settings

__all__ = ["EvaluationPool", "run_evaluation", "worker_pid"]

_db: Database | None = None


def _worker_settings(settings: Settings) -> Settings:
    """The service's settings for a read-only worker: one blocking connection, no SQLite
    checkpointer thread (the API process runs that), no migrations."""
    return settings.model_copy(update={
        "db_async": False, "sqlite_checkpoint_s": 0.0, "db_pool_size": 1, "db_max_overflow": 1,
        "migrate_on_startup": False,
    })


def _init_worker(settings: Settings) -> None:
    global _db
    _db = Database(settings.database_url, settings)


def run_evaluation(experiment_id: int, request: EvaluateRequest, max_decisions: int) -> EvaluateResponse:
    """In a worker: read the experiment's log in one read transaction and evaluate ``request``."""
    assert _db is not None, "the worker's database is opened by the pool's initializer"
    with _db.transaction(write=False) as session:
        data = evaluation.load_log(session, VersionCache(), experiment_id, request, max_decisions)
    return evaluation.evaluate_candidates(data, request.candidates)


def worker_pid() -> int:
    """The process id of the worker that runs it (for checks that the work leaves the API process)."""
    return os.getpid()


class EvaluationPool:
    """The API process's handle on the evaluation workers; started on first use."""

    def __init__(self, settings: Settings) -> None:
        self.workers = settings.evaluate_workers
        self._settings = _worker_settings(settings)
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = ProcessPoolExecutor(
                    max_workers=self.workers, mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_worker, initargs=(self._settings,),
                )
            return self._executor

    async def submit(self, fn: Any, *args: Any) -> Any:
        """``fn(*args)`` in a worker process, awaited without blocking the event loop.

        A worker that died (killed, out of memory) breaks the whole pool (``BrokenProcessPool``);
        the broken pool is then replaced by a fresh one, started on the next use. A pool found
        broken when the request is submitted (its worker died while idle) is replaced and the
        request submitted to the new one; a request whose worker died while it ran is answered
        503 ``evaluation_worker_failed`` (retryable: nothing is written, and the next request
        gets a new worker), not run again, since its own work may be what killed the worker."""
        executor = self.executor()
        try:
            future: Future[Any] = executor.submit(fn, *args)
        except BrokenProcessPool:
            self._discard(executor)
            executor = self.executor()
            future = executor.submit(fn, *args)
        try:
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            self._discard(executor)
            raise Unavailable(
                "The evaluation worker stopped before answering; retry (a new worker is started).",
                code="evaluation_worker_failed",
            ) from None

    def _discard(self, executor: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is executor:
                self._executor = None
        executor.shutdown(wait=False, cancel_futures=True)

    async def evaluate(self, experiment_id: int, body: EvaluateRequest, max_decisions: int) -> EvaluateResponse:
        result: EvaluateResponse = await self.submit(run_evaluation, experiment_id, body, max_decisions)
        return result

    def shutdown(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)
