"""The experiment's prior snapshots (population priors of pooled experiments)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.api.routes.experiments import ExperimentId
from app.schemas.priors import PriorRefreshRequest, PriorSnapshotList, PriorSnapshotOut
from app.services import priors as service
from app.services.workers import WorkerPool

router = APIRouter(prefix="/experiments", tags=["experiments"])

_REFRESH_ERRORS = problem_responses(401, 403, 404, 409, 413, 422, 500, 503, described={
    409: "The experiment's current version has no pooling (code: pooling_not_configured).",
    422: "Invalid request (validation_error, malformed_json; cutoff_in_future: a cutoff after now).",
    503: "The database is unavailable (code: database_unavailable), or the worker process computing "
    "the prior stopped before answering (code: worker_failed); retry after Retry-After seconds.",
})


@router.post(
    "/{experiment_id}/priors",
    response_model=PriorSnapshotOut,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": PriorSnapshotOut, "description": "The snapshot of this cutoff existed already."},
        **_REFRESH_ERRORS,
    },
    summary="Refresh the population prior now: a new snapshot for the current config version",
    description="Computes the prior from every player's decisions made and rewards logged up to cutoff "
    "(default now) and stores it as an immutable snapshot of period manual:<cutoff>; later decisions "
    "of the current version use it (decisions made meanwhile use the previous snapshot). 201 with the "
    "new snapshot; 200 with the one already made for this period (also when several processes or "
    "requests asked for it at once: the first computes it, the others wait and answer it). "
    "With too few data the snapshot has pooled false and decisions stay unpooled. Failures change nothing: 503 database_unavailable "
    "(the database failed) or worker_failed (the worker process died), 500 "
    "prior_computation_failed (the numbers failed); the previous snapshot stays in use.",
)
async def refresh_prior(
    experiment_id: ExperimentId,
    tx: TxDep,
    request: Request,
    body: Annotated[PriorRefreshRequest | None, Body()] = None,
) -> Response:
    now, cutoff = tx.clock(), body.cutoff if body is not None else None
    tx.write = False  # the key check only; the refresh runs its own transactions
    principal = await tx.authorize()
    pool: WorkerPool = request.app.state.worker_pool
    done = await run_in_threadpool(service.refresh, tx.db, tx.versions, experiment_id, now, cutoff,
                                   metrics=tx.metrics, compute=pool.prior_computer(), actor=principal.actor)
    return Response(
        done.snapshot.__pydantic_serializer__.to_json(done.snapshot),
        status.HTTP_201_CREATED if done.created else status.HTTP_200_OK,
        media_type="application/json",
    )


@router.get(
    "/{experiment_id}/priors",
    response_model=PriorSnapshotList,
    responses=problem_responses(401, 403, 404, 422),
    summary="The experiment's prior snapshots, newest first",
)
async def list_priors(
    experiment_id: ExperimentId,
    tx: TxDep,
    version: Annotated[
        int | None, Query(ge=1, le=2**31 - 1, description="Only this config version's snapshots.")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
) -> PriorSnapshotList:
    return await tx.run(lambda s: service.list_snapshots(s, experiment_id, version, limit, offset))
