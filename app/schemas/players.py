"""Player, decision and reward schemas."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import AwareDatetime, Field, StrictBool, StrictInt

from app.bandit.config import MAX_ARMS
from app.schemas.common import DECISION_ID_PATTERN, IsoDate, RequestModel, ResponseModel

__all__ = [
    "ArmRef",
    "ArmStats",
    "DecisionOut",
    "DeliveryOut",
    "DeliveryRequest",
    "HistoryPage",
    "NextArmRequest",
    "PlanDay",
    "PlanOut",
    "PlanRequest",
    "PlayerSummary",
    "RewardOut",
    "RewardRequest",
]


class NextArmRequest(RequestModel):
    date: IsoDate | None = Field(
        None, description="The player's local calendar day (YYYY-MM-DD); default: today in UTC."
    )
    available_arms: Annotated[list[Annotated[str, Field(min_length=1, max_length=100)]], Field(
        min_length=1, max_length=MAX_ARMS,
        description="The names of the arms that can be shown to the player on this date (default: every "
        "arm). A new decision is made among these only: the other arms get probability 0, the floor applies "
        "among these, the reason ends with ':avail' and the set is stored with the decision. An empty list or "
        "an unknown name is refused with 422 (unknown_arm) and nothing is written. A date already decided is "
        "answered with its decision whatever this field says.",
    )] | None = None
    plan_id: Annotated[str, Field(min_length=1, max_length=64, pattern=DECISION_ID_PATTERN)] | None = Field(
        None,
        description="Record the decision an offline plan (POST /players/{pid}/plan) gave for this date, which the "
        "backend used while it could not reach Stride: stored with reason plan, the plan's probabilities and a "
        "reference to the plan. Idempotent; a date already decided otherwise answers 409 date_decided with the "
        "existing decision; another player's or experiment's plan 404 plan_not_found; a date outside the plan 422 "
        "date_not_in_plan. Not combined with available_arms (the plan's own set applies). With a context, it must "
        "equal the context the plan decided that date in (422 plan_with_context otherwise): the plan fixed it.",
    )
    context: Annotated[dict[Annotated[str, Field(max_length=64)], Any], Field(max_length=32)] | None = Field(
        None,
        description="The day's context (docs/context.md): the experiment's context features by name, a number, "
        "true/false or a level; null or absent: missing. Checked before anything is written: an unknown feature, "
        "a wrong type or a value out of range answers 422 invalid_context (feature, reason: unknown, type or range). "
        "Stored with a new decision; a date already decided is answered with its decision whatever this says.",
    )


MAX_PLAN_DAYS = 14


ContextValues = Annotated[dict[Annotated[str, Field(max_length=64)], Any], Field(max_length=32)]


class PlanRequest(RequestModel):
    start_date: IsoDate = Field(description="The plan's first date (after the player's latest decision).")
    days: Annotated[StrictInt, Field(ge=1, le=MAX_PLAN_DAYS, description="How many dates, 1..14.")]
    available_arms: Annotated[list[Annotated[str, Field(min_length=1, max_length=100)]], Field(
        min_length=1, max_length=MAX_ARMS,
        description="The arms the plan may choose on every date (default: every arm), as for next-arm.",
    )] | None = None
    contexts: Annotated[dict[IsoDate, ContextValues], Field(max_length=MAX_PLAN_DAYS)] | None = Field(
        None,
        description="The context known in advance per planned date (docs/context.md), e.g. "
        "{\"2026-03-02\": {\"weekend\": true}}: each date's values checked as next-arm's context (422 "
        "invalid_context with the date); a feature not given for a date, or a date not given, is missing. A "
        "date outside the plan answers 422 context_date_not_in_plan. The plan decides each date in its context "
        "and records it with the date's decision.",
    )


class PlanDay(ResponseModel):
    date: dt.date
    day: int = Field(description="The study day the plan assumed (the next ones after its basis).")
    arm: ArmRef
    propensity: float
    probabilities: list[float]
    reason: str = Field(description="The branch of the policy that chose the arm (as a decision's reason).")
    forced: bool
    context: dict[str, Any] | None = Field(
        None, description="The context the date was decided in (the features given a value); null: none given.")


class PlanOut(ResponseModel):
    plan_id: str
    player_id: str
    config_version: int
    start_date: dt.date
    days: int
    basis_decisions: int = Field(description="The decisions of the player's log the plan was computed from.")
    basis_rewards: int = Field(description="Of those, the rewards it learnt from.")
    available_arms: list[str] | None = None
    prior_snapshot_id: int | None = None
    created_at: dt.datetime
    items: list[PlanDay]


class RewardRequest(RequestModel):
    decision_id: Annotated[str, Field(min_length=1, max_length=64, pattern=DECISION_ID_PATTERN)]
    steps: Annotated[
        StrictInt,
        Field(
            ge=0,
            description="The day's step count: a JSON integer, 0 <= steps <= STRIDE_MAX_STEPS "
            "(default 1,000,000). Floats, strings and booleans are refused.",
        ),
    ]
    replace: StrictBool = Field(
        False, description="Overwrite a different value already stored for this decision."
    )


class DeliveryRequest(RequestModel):
    delivered: StrictBool = Field(description="Whether the intervention reached the player.")
    at: AwareDatetime | None = Field(
        None, description="When it was delivered or found undeliverable (ISO 8601 with a UTC offset); default: "
        "the time the report arrives.",
    )
    replace: StrictBool = Field(
        False, description="Overwrite a different answer already stored for this decision."
    )


class DeliveryOut(ResponseModel):
    decision_id: str
    delivered: bool
    delivered_at: dt.datetime
    status: Literal["stored", "unchanged", "replaced"]


class ArmRef(ResponseModel):
    index: int
    name: str


class DecisionOut(ResponseModel):
    decision_id: str
    player_id: str
    arm: ArmRef
    day: int = Field(description="Study day t: 1 + the number of the player's earlier decisions.")
    date: dt.date
    propensity: float = Field(description="Probability the policy had of choosing this arm.")
    probabilities: list[float] | None = Field(
        None,
        description="The probability the policy gave each arm, in arm-index order (K floats summing to 1; "
        "the chosen arm's entry equals propensity); null for decisions made before the distribution was logged.",
    )
    reason: str | None = Field(
        None,
        description="Which branch of the policy chose the arm: forced (forced exploration's quota draw), "
        "explore (the strategy's uniform exploration), exploit (the highest score, ties shared), sample (a "
        "draw from the strategy's posterior, Thompson sampling), floor (the min_propensity floor's uniform "
        "draw), fallback (the policy could not compute, e.g. a non-finite estimate: uniform over the "
        "available arms), plan (recorded from an offline plan, plan_id); with the suffix ':avail' when the decision was made among fewer than all arms "
        "(available_arms); null for decisions made before the reason was logged.",
    )
    forced: bool = Field(description="Chosen by forced exploration.")
    config_version: int
    prior_snapshot_id: int | None = Field(
        None,
        description="The prior snapshot (GET /experiments/{id}/priors) the decision was pooled with; null: "
        "decided without one (pooling off, or no snapshot of its config version yet).",
    )
    available_arms: list[str] | None = Field(
        None,
        description="The names of the arms the decision was made among (index order); null: every arm of its "
        "config version.",
    )
    plan_id: str | None = Field(None, description="The offline plan it was recorded from; null: decided live.")
    delivered: bool | None = Field(
        None, description="Whether the intervention reached the player (POST .../delivery); null: not reported."
    )
    delivered_at: dt.datetime | None = Field(None, description="When, as reported (null: not reported).")
    steps: int | None = Field(None, description="The day's reward, once posted.")
    created_at: dt.datetime
    rewarded_at: dt.datetime | None = None
    context: dict[str, Any] | None = Field(
        None, description="The day's context the decision was made in (the features sent with a value); null: none sent.")


class RewardOut(ResponseModel):
    decision_id: str
    steps: int
    status: Literal["stored", "unchanged", "replaced"]
    rewarded_at: dt.datetime


class ArmStats(ResponseModel):
    index: int
    name: str
    pulls: int
    rewarded: int
    mean_steps: float | None


class PlayerSummary(ResponseModel):
    player_id: str
    experiment_id: int
    created_at: dt.datetime
    decisions: int
    rewarded: int
    latest_day: int | None
    latest_date: dt.date | None
    arms: list[ArmStats] = Field(description="Per arm of the current config version.")
    recent: list[DecisionOut] = Field(description="The latest decisions, newest first.")


class HistoryPage(ResponseModel):
    items: list[DecisionOut]
    next_after_day: int | None = Field(
        None, description="Pass as after_day to get the next page; null on the last page."
    )
