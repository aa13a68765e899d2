"""Access: the calling key (``GET /key``) and an experiment's audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import Connection

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.api.roles import ENDPOINT_ROLES
from app.api.routes.experiments import ExperimentId
from app.schemas.audit import AuditPage
from app.schemas.experiments import OwnKey
from app.services import audit as audit_service
from app.services import experiments as experiments_service
from app.services import keys as keys_service
from app.services.keys import Principal

router = APIRouter(tags=["access"])


@router.get(
    "/key",
    response_model=OwnKey,
    responses=problem_responses(401, 403),
    summary="The calling key: its id, role, experiment, expiry and the operations its role may call",
    description="For a client (the dashboard) to show only what the key can do. The deployment's "
    "admin key from the environment (STRIDE_ADMIN_KEY) answers with id STRIDE_ADMIN_KEY.",
)
async def get_own_key(tx: TxDep) -> OwnKey:
    def work(session: Connection, p: Principal) -> OwnKey:
        operations = [op for op, roles in ENDPOINT_ROLES.items() if p.role in roles]
        return OwnKey(**keys_service.own_key(session, p).model_dump(), operations=operations)

    return await tx.run_as(work)


@router.get(
    "/experiments/{experiment_id}/audit",
    response_model=AuditPage,
    responses=problem_responses(401, 403, 404, 422),
    summary="The experiment's audit log, oldest first, a page at a time",
    description="One row per write made with a key (experiment create and update, key create and "
    "revoke, void, manual prior refresh), written in the write's transaction; rows are never changed "
    "or deleted. Also in the export (GET /experiments/{id}/export?records=audit).",
)
async def list_audit(
    experiment_id: ExperimentId,
    tx: TxDep,
    after_id: Annotated[int, Query(ge=0, le=2**63 - 1, description="Return rows with id > after_id.")] = 0,
    limit: Annotated[int, Query(ge=1, le=500)] = 100,
) -> AuditPage:
    def work(session: Connection) -> AuditPage:
        experiments_service.require_experiment(session, experiment_id)
        return audit_service.list_page(session, experiment_id, after_id, limit)

    return await tx.run(work)
