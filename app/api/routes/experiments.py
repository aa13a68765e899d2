"""Admin endpoints: experiments, their versions and client keys."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Body, Query, Response, status

from app.api.deps import AdminDep, SessionDep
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

router = APIRouter(prefix="/experiments", tags=["experiments (admin)"])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 409, 422),
    summary="Create an experiment (version 1)",
)
def create_experiment(body: ExperimentCreate, session: SessionDep, _: AdminDep) -> ExperimentOut:
    return service.create_experiment(session, body, _now())


@router.get(
    "", response_model=ExperimentList, responses=problem_responses(401, 403, 422), summary="List experiments"
)
def list_experiments(
    session: SessionDep,
    _: AdminDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> ExperimentList:
    return service.list_experiments(session, limit, offset)


@router.get(
    "/{experiment_id}",
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 404, 422),
    summary="Read an experiment (its current version)",
)
def get_experiment(experiment_id: int, session: SessionDep, _: AdminDep) -> ExperimentOut:
    return service.get_experiment(session, experiment_id)


@router.patch(
    "/{experiment_id}",
    response_model=ExperimentOut,
    responses=problem_responses(401, 403, 404, 409, 422),
    summary="Update an experiment; a changed config becomes a new version",
    description="Later decisions use the new version; earlier decisions keep theirs. Arms may be "
    "renamed, revalued or appended but not removed (code arms_removed).",
)
def update_experiment(
    experiment_id: int, body: ExperimentUpdate, session: SessionDep, _: AdminDep
) -> ExperimentOut:
    return service.update_experiment(session, experiment_id, body, _now())


@router.get(
    "/{experiment_id}/versions/{version}",
    response_model=ExperimentVersionOut,
    responses=problem_responses(401, 403, 404, 422),
    summary="Read one config version of an experiment",
)
def get_version(experiment_id: int, version: int, session: SessionDep, _: AdminDep) -> ExperimentVersionOut:
    return service.get_version(session, experiment_id, version)


@router.post(
    "/{experiment_id}/keys",
    status_code=status.HTTP_201_CREATED,
    response_model=ApiKeyCreated,
    responses=problem_responses(401, 403, 404, 422),
    summary="Issue a client key for this experiment (the key is shown only here)",
)
def create_key(
    experiment_id: int, session: SessionDep, _: AdminDep, body: Annotated[ApiKeyCreate | None, Body()] = None
) -> ApiKeyCreated:
    service.require_experiment(session, experiment_id)
    return keys_service.create_key(session, "client", experiment_id, body.label if body else None, _now())


@router.get(
    "/{experiment_id}/keys",
    response_model=list[ApiKeyOut],
    responses=problem_responses(401, 403, 404, 422),
    summary="List the experiment's client keys (without the keys themselves)",
)
def list_keys(experiment_id: int, session: SessionDep, _: AdminDep) -> list[ApiKeyOut]:
    service.require_experiment(session, experiment_id)
    return keys_service.list_client_keys(session, experiment_id)


@router.delete(
    "/{experiment_id}/keys/{key_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=problem_responses(401, 403, 404, 422),
    summary="Revoke a client key (idempotent)",
)
def revoke_key(experiment_id: int, key_id: str, session: SessionDep, _: AdminDep) -> Response:
    keys_service.revoke_client_key(session, experiment_id, key_id, _now())
    return Response(status_code=status.HTTP_204_NO_CONTENT)
