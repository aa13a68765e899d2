"""Client endpoints, scoped to the client key's experiment: decisions, rewards, players."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from fastapi import APIRouter, Body, Path, Query, Response, status
from fastapi.exceptions import RequestValidationError

from app.api.deps import TxDep
from app.api.problems import problem_responses
from app.schemas.common import DECISION_ID_PATTERN, PLAYER_ID_PATTERN
from app.schemas.players import (
    DecisionOut,
    DeliveryOut,
    DeliveryRequest,
    HistoryPage,
    NextArmRequest,
    PlanOut,
    PlanRequest,
    PlayerSummary,
    RewardOut,
    RewardRequest,
)
from app.services import plans as plans_service
from app.services import players as service

router = APIRouter(prefix="/players", tags=["players (client)"])

PlayerIdPath = Annotated[
    str,
    Path(
        min_length=1,
        max_length=128,
        pattern=PLAYER_ID_PATTERN,
        description="The client's id for the player (1-128 of A-Z a-z 0-9 . _ : @ -).",
    ),
]


def _json(model: DecisionOut | RewardOut | DeliveryOut, created: bool) -> Response:
    """The answer of the two hot routes, serialised once by the model's own pydantic serializer.

    Returning a ``Response`` skips FastAPI's re-validation of a model the service has just built
    (``response_model`` still documents it); the bytes are those FastAPI would send.
    """
    return Response(
        model.__pydantic_serializer__.to_json(model),
        status.HTTP_201_CREATED if created else status.HTTP_200_OK,
        media_type="application/json",
    )


_NEXT_ARM_ERRORS = problem_responses(401, 403, 404, 409, 413, 422, described={
    422: "Invalid request (validation_error, malformed_json: e.g. a date that is not a "
    "calendar date YYYY-MM-DD), or a new decision's date outside the experiment's accepted dates "
    "(date_out_of_range; the problem's earliest_date and latest_date give the range), an available_arms "
    "name the experiment does not have (unknown_arm), a date outside the plan given (date_not_in_plan), "
    "plan_id with available_arms (plan_with_available_arms) or with a context other than the plan's for the date "
    "(plan_with_context), or a context "
    "the experiment's features do not accept (invalid_context). Nothing is written.",
    404: "plan_not_found: the plan_id is not one of this player's plans in this experiment.",
})


@router.post(
    "/{player_id}/next-arm",
    response_model=DecisionOut,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": DecisionOut, "description": "The decision already made for this player and date."},
        **_NEXT_ARM_ERRORS,
    },
    summary="The player's intervention for a day (get or create; idempotent per player and date)",
    description="Creates the player on first use. 201 with a new decision, 200 with the one already "
    "made for this date (also under concurrent calls). A date before the player's latest decision "
    "is refused with 409 date_before_latest. The study day t is 1 + the number of the player's "
    "earlier decisions. On an experiment with the real calendar (the default) a new decision's date "
    "must lie between the experiment's creation date (UTC) minus max_days_behind and today in UTC "
    "plus max_days_ahead (the experiment's values, else the deployment's STRIDE_MAX_DAYS_BEHIND and "
    "STRIDE_MAX_DAYS_AHEAD); any other date is refused with 422 date_out_of_range and nothing is "
    "written. A date already decided is answered as before even if it is now outside that range. "
    "An experiment with the virtual calendar accepts every date.",
)
async def next_arm(
    player_id: PlayerIdPath,
    tx: TxDep,
    body: Annotated[NextArmRequest | None, Body()] = None,
) -> Response:
    now = tx.clock()
    today = now.astimezone(dt.UTC).date()
    date = body.date if body is not None and body.date is not None else today
    available = body.available_arms if body is not None else None
    plan_id = body.plan_id if body is not None else None
    context = body.context if body is not None else None
    ahead, behind = tx.settings.max_days_ahead, tx.settings.max_days_behind
    result = await tx.client(
        lambda s, c: service.next_arm(
            s, tx.versions, c.experiment_id, c.current_version, player_id, date, now,
            c.dates.window(today, ahead, behind), tx.priors, available, plan_id, context,
        )
    )
    if result.created:
        tx.metrics.decisions.labels(str(result.experiment_id), result.decision.arm.name).inc()
    return _json(result.decision, result.created)


@router.post(
    "/{player_id}/plan",
    response_model=PlanOut,
    status_code=status.HTTP_201_CREATED,
    responses=problem_responses(401, 403, 409, 413, 422, described={
        409: "The plan's start date is not after the player's latest decision (date_before_latest).",
        422: "Invalid request (validation_error, malformed_json), a date outside the experiment's accepted dates "
        "(date_out_of_range), an unknown available arm (unknown_arm), a context the experiment's features do not "
        "accept (invalid_context, with the date) or given for a date outside the plan (context_date_not_in_plan). "
        "Nothing is written.",
    }),
    summary="An offline plan: the player's decisions for the next days if no further reward arrived",
    description="For a backend that may not reach Stride for some days: the decisions for `days` (1-14) dates "
    "from `start_date`, computed from the player's log as it stands (the plan's basis) as the policy would "
    "decide if no further reward arrived, with their own counter-based draws (so the plan is reproducible). "
    "Stored and immutable; record a date's decision once it was used with next-arm {\"date\", \"plan_id\"}. "
    "Creates the player on first use.",
)
async def create_plan(
    player_id: PlayerIdPath,
    body: PlanRequest,
    tx: TxDep,
) -> Response:
    now = tx.clock()
    today = now.astimezone(dt.UTC).date()
    ahead, behind = tx.settings.max_days_ahead, tx.settings.max_days_behind
    out = await tx.client(
        lambda s, c: plans_service.create_plan(
            s, tx.versions, c.experiment_id, c.current_version, player_id, body.start_date, body.days, now,
            c.dates.window(today, ahead, behind), tx.priors, body.available_arms, body.contexts,
        )
    )
    return Response(out.__pydantic_serializer__.to_json(out), status.HTTP_201_CREATED, media_type="application/json")


@router.post(
    "/{player_id}/rewards",
    response_model=RewardOut,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": RewardOut, "description": "The same value again (unchanged) or replaced."},
        **problem_responses(401, 403, 404, 409, 413, 422),
    },
    summary="Attach the day's steps to a decision",
    description="201 stored; 200 the same value again (idempotent) or replaced with replace=true; "
    "409 reward_conflict for a different value without replace; 404 decision_not_found.",
)
async def post_reward(
    player_id: PlayerIdPath,
    body: RewardRequest,
    tx: TxDep,
) -> Response:
    if body.steps > tx.settings.max_steps:
        raise RequestValidationError(
            [
                {
                    "type": "less_than_equal",
                    "loc": ("body", "steps"),
                    "msg": f"Input should be less than or equal to {tx.settings.max_steps}",
                }
            ]
        )
    now = tx.clock()
    result = await tx.client(
        lambda s, c: service.post_reward(
            s, c.experiment_id, player_id, body.decision_id, body.steps, body.replace, now
        )
    )
    tx.metrics.rewards.labels(str(result.experiment_id), result.reward.status).inc()
    return _json(result.reward, result.created)


@router.post(
    "/{player_id}/decisions/{decision_id}/delivery",
    response_model=DeliveryOut,
    status_code=status.HTTP_201_CREATED,
    responses={
        200: {"model": DeliveryOut, "description": "The same answer again (unchanged) or replaced."},
        **problem_responses(401, 403, 404, 409, 413, 422),
    },
    summary="Record whether the decision's intervention reached the player",
    description="201 stored; 200 the same delivered value again (idempotent; the first `at` is kept) or "
    "replaced with replace=true; 409 delivery_conflict for a different value without replace; 404 "
    "decision_not_found. With the experiment's undelivered=ignore, the reward of a decision reported "
    "undelivered is not learnt from by the player's later decisions.",
)
async def post_delivery(
    player_id: PlayerIdPath,
    decision_id: Annotated[str, Path(min_length=1, max_length=64, pattern=DECISION_ID_PATTERN)],
    body: DeliveryRequest,
    tx: TxDep,
) -> Response:
    now = tx.clock()
    result = await tx.client(
        lambda s, c: service.post_delivery(
            s, c.experiment_id, player_id, decision_id, body.delivered, body.at, body.replace, now
        )
    )
    return _json(result.delivery, result.created)


@router.get(
    "/{player_id}",
    response_model=PlayerSummary,
    responses=problem_responses(401, 403, 404, 422),
    summary="The player's summary and most recent decisions",
)
async def get_player(
    player_id: PlayerIdPath,
    tx: TxDep,
) -> PlayerSummary:
    recent = tx.settings.recent_history
    return await tx.client(lambda s, c: service.summary(s, tx.versions, c.experiment_id, player_id, recent))


@router.get(
    "/{player_id}/history",
    response_model=HistoryPage,
    responses=problem_responses(401, 403, 404, 422),
    summary="The player's decisions in day order, a page at a time",
)
async def get_history(
    player_id: PlayerIdPath,
    tx: TxDep,
    after_day: Annotated[
        int, Query(ge=0, le=2**31 - 1, description="Return decisions with day > after_day.")
    ] = 0,
    limit: Annotated[int, Query(ge=1, description="Page size, at most STRIDE_HISTORY_PAGE_MAX (500).")] = 100,
) -> HistoryPage:
    if limit > tx.settings.history_page_max:
        raise RequestValidationError(
            [
                {
                    "type": "less_than_equal",
                    "loc": ("query", "limit"),
                    "msg": f"Input should be less than or equal to {tx.settings.history_page_max}",
                }
            ]
        )
    return await tx.client(
        lambda s, c: service.history(s, tx.versions, c.experiment_id, player_id, after_day, limit)
    )


@router.delete(
    "/{player_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=problem_responses(401, 403, 404, 422),
    summary="Erase the player: every decision and reward",
)
async def delete_player(player_id: PlayerIdPath, tx: TxDep) -> Response:
    await tx.client(lambda s, c: service.delete_player(s, c.experiment_id, player_id))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
