"""Experiments, their versions and keys (roles per endpoint: app.api.roles)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Path, Query, Response, status
from sqlalchemy import Connection

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.schemas.experiments import (
    ApiKeyCreate,
    ApiKeyCreated,
    ApiKeyOut,
    ExperimentCreate,
    ExperimentList,
    ExperimentOut,
    ExperimentUpdate,
    ExperimentVersionOut,
)
from app.services import experiments as service
from app.services import keys as keys_service
from app.services.keys import Principal

router = APIRouter(prefix="/experiments", tags=["experiments"])

# Ids and versions beyond the columns' range (BIGINT ids, INTEGER versions) are refused with 422
# instead of reaching the database, where they would overflow into a 500.
ExperimentId = Annotated[int, Path(ge=1, le=2**63 - 1)]
VersionNo = Annotated[int, Path(ge=1, le=2**31 - 1)]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 409, 413, 422),
    summary="Create an experiment (version 1)",
)
async def create_experiment(body: ExperimentCreate, tx: TxDep) -> ExperimentOut:
    now = tx.clock()
    return await tx.run_as(lambda s, p: service.create_experiment(s, body, now, p.actor))


@router.get(
    "",
    response_model=ExperimentList,
    responses=problem_responses(401, 403, 422),
    summary="List experiments (a key of one experiment: that one)",
)
async def list_experiments(
    tx: TxDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**63 - 1)] = 0,
) -> ExperimentList:
    return await tx.run_as(lambda s, p: service.list_experiments(s, limit, offset, p.experiment_id))


@router.get(
    "/{experiment_id}",
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 404, 422),
    summary="Read an experiment (its current version)",
)
async def get_experiment(experiment_id: ExperimentId, tx: TxDep) -> ExperimentOut:
    return await tx.run(lambda s: service.get_experiment(s, experiment_id))


@router.patch(
    "/{experiment_id}",
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 404, 409, 413, 422),
    summary="Update an experiment; a changed config becomes a new version",
    description="Later decisions use the new version; earlier decisions keep theirs. Arms may be "
    "renamed, revalued or appended but not removed (code arms_removed).",
)
async def update_experiment(experiment_id: ExperimentId, body: ExperimentUpdate, tx: TxDep) -> ExperimentOut:
    now = tx.clock()
    return await tx.run_as(lambda s, p: service.update_experiment(s, experiment_id, body, now, p.actor))


@router.get(
    "/{experiment_id}/versions/{version}",
    response_model=ExperimentVersionOut,
    responses=problem_responses(401, 403, 404, 422),
    summary="Read one config version of an experiment",
)
async def get_version(experiment_id: ExperimentId, version: VersionNo, tx: TxDep) -> ExperimentVersionOut:
    return await tx.run(lambda s: service.get_version(s, experiment_id, version))


@router.post(
    "/{experiment_id}/keys",
    status_code=status.HTTP_201_CREATED,
    response_model=ApiKeyCreated,
    responses=problem_responses(401, 403, 404, 413, 422, described={
        403: "The key's role cannot use this endpoint, or a manager key asked for a manager key "
        "(code: role_forbidden).",
        422: "Invalid request (validation_error, malformed_json; expires_in_past: expires_at not after now).",
    }),
    summary="Issue a client, analyst or manager key for this experiment (the key is shown only here)",
)
async def create_key(
    experiment_id: ExperimentId, tx: TxDep, body: Annotated[ApiKeyCreate | None, Body()] = None
) -> ApiKeyCreated:
    now, body = tx.clock(), body or ApiKeyCreate.model_validate({})

    def work(session: Connection, p: Principal) -> ApiKeyCreated:
        service.require_experiment(session, experiment_id)
        return keys_service.create_key(
            session, body.role, experiment_id, body.label, now, expires_at=body.expires_at, actor=p.actor
        )

    return await tx.run_as(work)


@router.get(
    "/{experiment_id}/keys",
    response_model=list[ApiKeyOut],
    responses=problem_responses(401, 403, 404, 422),
    summary="List the experiment's keys, of every role (without the keys themselves)",
)
async def list_keys(experiment_id: ExperimentId, tx: TxDep) -> list[ApiKeyOut]:
    def work(session: Connection) -> list[ApiKeyOut]:
        service.require_experiment(session, experiment_id)
        return keys_service.list_keys(session, experiment_id)

    return await tx.run(work)


@router.delete(
    "/{experiment_id}/keys/{key_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=problem_responses(401, 403, 404, 422, described={
        403: "The key's role cannot use this endpoint, or a manager key asked to revoke a manager "
        "key (code: role_forbidden).",
    }),
    summary="Revoke a key of this experiment (idempotent)",
)
async def revoke_key(experiment_id: ExperimentId, key_id: str, tx: TxDep) -> Response:
    now = tx.clock()
    await tx.run_as(lambda s, p: keys_service.revoke_key(s, experiment_id, key_id, now, p.actor))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
