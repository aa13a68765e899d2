"""Void a player's latest decision (a decision made for a wrong date)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Path

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.api.routes.experiments import ExperimentId
from app.api.routes.players import PlayerIdPath
from app.schemas.common import DECISION_ID_PATTERN
from app.schemas.voids import VoidedDecisionOut, VoidRequest
from app.services import voids as service

router = APIRouter(prefix="/experiments", tags=["experiments"])

_ERRORS = problem_responses(401, 403, 404, 409, 413, 422, described={
    409: "The decision cannot be voided: it has a reward (decision_rewarded) or a later "
    "decision exists (decision_not_latest). Nothing is changed.",
})

DecisionIdPath = Annotated[
    str, Path(min_length=1, max_length=64, pattern=DECISION_ID_PATTERN, description="The decision's decision_id.")
]


@router.post(
    "/{experiment_id}/players/{player_id}/decisions/{decision_id}/void",
    response_model=VoidedDecisionOut,
    responses=_ERRORS,
    summary="Void the player's latest decision while it has no reward (it leaves the log; kept for audit)",
    description="For a decision made for a wrong date (a typo, a device clock that jumped). The decision "
    "moves to an audit record (when, by which key, the optional reason; and a row of the audit log) and leaves the player's "
    "log: the history and summary no longer show it, and the next next-arm decides that study day "
    "again for the date it is asked for. Only the latest decision of the player, and only while it has "
    "no reward: later decisions were computed from it, and a reward is data (409 decision_not_latest, "
    "decision_rewarded). Voiding an already voided decision answers its record again (idempotent). "
    "404 for an unknown experiment, player or decision, or one of another experiment or player.",
)
async def void_decision(
    experiment_id: ExperimentId,
    player_id: PlayerIdPath,
    decision_id: DecisionIdPath,
    tx: TxDep,
    body: Annotated[VoidRequest | None, Body()] = None,
) -> VoidedDecisionOut:
    now, reason = tx.clock(), body.reason if body else None
    return await tx.run_as(
        lambda s, p: service.void_decision(s, tx.versions, experiment_id, player_id, decision_id, p.actor, reason, now)
    )
