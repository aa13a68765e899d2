"""Endpoints over an experiment's whole log: evaluate candidate policies, export, report.

All read only. ``evaluate`` reads and computes in a worker process (``app.services.workers``:
reading the log and the estimators are CPU work that would hold this process's GIL), or with
``worker_processes`` = 0 in worker threads of this process;
``export`` streams pages read in their own short read transactions.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import Connection
from starlette.concurrency import run_in_threadpool

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.api.routes.experiments import ExperimentId
from app.schemas.study import EvaluateRequest, EvaluateResponse, StudyReport
from app.services import audit as audit_service
from app.services import evaluation as evaluation_service
from app.services import experiments as experiments_service
from app.services import study as service
from app.services.workers import WorkerPool

router = APIRouter(prefix="/experiments", tags=["study"])

_MEDIA = {"csv": "text/csv; charset=utf-8", "jsonl": "application/x-ndjson"}


@router.post(
    "/{experiment_id}/evaluate",
    response_model=EvaluateResponse,
    responses=problem_responses(401, 403, 404, 413, 422, 503, described={
        503: "The database is unavailable (code: database_unavailable), or the evaluation worker "
        "stopped before answering (code: worker_failed); retry after Retry-After seconds.",
    }),
    summary="Off-policy evaluation of candidate policies on the logged decisions",
    description="IPS, self-normalised IPS and doubly robust estimates of mean steps per decision "
    "had each candidate made the logged decisions (docs/evaluation.md), over the decisions with a "
    "reward and a logged distribution. Nothing is written. An experiment with more decisions than "
    "STRIDE_EVALUATE_MAX_DECISIONS is refused (413, code evaluation_too_large).",
)
async def evaluate(experiment_id: ExperimentId, body: EvaluateRequest, tx: TxDep, request: Request) -> EvaluateResponse:
    limit = tx.settings.evaluate_max_decisions
    pool: WorkerPool = request.app.state.worker_pool
    if pool.processes == 0:
        data = await tx.read(
            lambda s: evaluation_service.load_log(s, tx.versions, experiment_id, body, limit)
        )
        return await run_in_threadpool(evaluation_service.evaluate_candidates, data, body.candidates)
    await tx.authorize()  # 401 / 403 / 404 of another experiment here; the worker answers 404 / 413 / 422 as above would
    return await pool.evaluate(experiment_id, body, limit)


@router.get(
    "/{experiment_id}/export",
    responses={
        200: {"description": "One row per decision (or per audit log row), streamed.",
              "content": {"text/csv": {}, "application/x-ndjson": {}}},
        **problem_responses(401, 403, 404, 422),
    },
    response_class=StreamingResponse,
    summary="Export every decision, or the audit log, of the experiment (CSV or JSON Lines, streamed)",
    description="records=decisions (default): columns " + ", ".join(service.EXPORT_COLUMNS) + ". In CSV, "
    "probabilities is a JSON list and a missing value an empty field; rows in (player, day) order. "
    "records=audit: the experiment's audit log, columns " + ", ".join(audit_service.AUDIT_COLUMNS) + " "
    "(in CSV, detail is JSON text), oldest first.",
)
async def export(
    experiment_id: ExperimentId,
    tx: TxDep,
    request: Request,
    format: Annotated[Literal["csv", "jsonl"], Query(description="csv or jsonl")] = "csv",
    records: Annotated[
        Literal["decisions", "audit"], Query(description="decisions (the log) or audit (the audit log)")
    ] = "decisions",
) -> StreamingResponse:
    db = request.app.state.db

    def read() -> AbstractContextManager[Connection]:
        return db.transaction(write=False)  # type: ignore[no-any-return]

    if records == "audit":
        await tx.run(lambda s: experiments_service.require_experiment(s, experiment_id))
        chunks = audit_service.export_chunks(read, experiment_id, format, tx.settings.export_batch)
    else:
        names = await tx.run(lambda s: service.arm_names_by_version(s, tx.versions, experiment_id))
        chunks = service.export_chunks(read, experiment_id, names, format, tx.settings.export_batch)
    filename = f"experiment-{experiment_id}-{records}.{format}"
    return StreamingResponse(
        chunks, media_type=_MEDIA[format], headers={"Content-Disposition": f'attachment; filename="{filename}"'}
    )


@router.get(
    "/{experiment_id}/report",
    response_model=StudyReport,
    responses=problem_responses(401, 403, 404, 422),
    summary="The study report: per version and study day, per arm, and per context level",
    description="SQL aggregates over the experiment's decisions. With context features, `context` gives per "
    "feature of the current version and per level (binary true/false, a categorical level, a quarter of a "
    "numeric feature's declared range, or missing) the decisions, mean steps, arm mix and each arm's mean "
    "steps (docs/context.md).",
)
async def report(experiment_id: ExperimentId, tx: TxDep) -> StudyReport:
    return await tx.read(lambda s: service.report(s, tx.versions, experiment_id))
