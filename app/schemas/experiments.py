"""Experiment, version and key schemas. Strategy and oracle configs are the core's own unions."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import AwareDatetime, BeforeValidator, Field, StrictBool, StrictInt, model_validator

from app.bandit import BanditConfig, OracleConfig, StrategyConfig
from app.bandit.config import (
    MAX_ABS_ARM_VALUE,
    MAX_ARMS,
    MAX_FORCED_PULLS,
    MIN_ARMS,
    PoolingConfig,
)
from app.schemas.common import RequestModel, ResponseModel, StorableStr, timestamp_text

__all__ = [
    "ApiKeyCreate",
    "ApiKeyCreated",
    "ApiKeyOut",
    "Arm",
    "ExperimentConfig",
    "ExperimentCreate",
    "ExperimentList",
    "ExperimentOut",
    "ExperimentUpdate",
    "ExperimentVersionOut",
    "KeyRole",
    "OwnKey",
    "PriorRefresh",
]

Name = Annotated[StorableStr, Field(min_length=1, max_length=200)]
Seed = Annotated[StrictInt, Field(ge=0, lt=2**63, description="Seed of the decision randomness.")]
ForcedPulls = Annotated[
    StrictInt,
    Field(ge=0, le=MAX_FORCED_PULLS, description="Pulls of every arm (in random order) before the strategy engages."),
]


CalendarKind = Annotated[
    Literal["real", "virtual"],
    Field(
        description="Which dates next-arm accepts for a new decision. real: between the experiment's "
        "creation date (UTC) minus max_days_behind and today in UTC plus max_days_ahead (others: 422 "
        "date_out_of_range). virtual: every date (simulations, replays, load tests on made-up dates)."
    ),
]
DaysAhead = Annotated[
    StrictInt,
    Field(
        ge=0,
        le=3660,
        description="Real calendar: next-arm refuses a new decision's date more than this many days "
        "after today in UTC. null: the deployment's STRIDE_MAX_DAYS_AHEAD (default 1, so every time "
        "zone's today is accepted).",
    ),
]
DaysBehind = Annotated[
    StrictInt,
    Field(
        ge=0,
        le=3660,
        description="Real calendar: next-arm refuses a new decision's date more than this many days "
        "before the experiment's creation date (UTC). null: the deployment's STRIDE_MAX_DAYS_BEHIND "
        "(default 7).",
    ),
]

MinPropensity = Annotated[
    float,
    Field(
        strict=True,
        ge=0.0,
        le=0.5,
        description="The probability floor f: every decision gives every arm a probability of at least f "
        "(the strategy's distribution p is mixed as f + (1 - K f) p, in forced exploration too). "
        "0 <= f <= 1/K for K arms; 0 (the default) leaves every strategy's own distribution unchanged.",
    ),
]


class PriorRefresh(RequestModel):
    """When the service refreshes the experiment's prior snapshot by itself."""

    daily_at_utc_hour: Annotated[
        StrictInt,
        Field(
            ge=0,
            le=23,
            description="Every day at this hour (UTC): the snapshot of period daily:YYYY-MM-DD, computed "
            "from the rewards logged up to that day's HH:00 UTC, made once by whichever API process "
            "gets there first (within STRIDE_PRIOR_REFRESH_POLL_S of the hour).",
        ),
    ]


PoolingField = Annotated[
    PoolingConfig | None,
    Field(
        description="Learning across players: decisions combine the player's own data with a population "
        "prior estimated from the experiment's other players (the latest prior snapshot of this "
        "version; POST /experiments/{id}/priors or prior_refresh make them). null: every player "
        "learns alone."
    ),
]
PriorRefreshField = Annotated[
    PriorRefresh | None,
    Field(
        description="The snapshot schedule (with pooling). null: snapshots only by POST "
        "/experiments/{id}/priors."
    ),
]


Undelivered = Literal["learn", "ignore"]
UndeliveredField = Annotated[
    Undelivered,
    Field(
        description="What learning does with the reward of a decision reported undelivered (POST "
        "/players/{pid}/decisions/{id}/delivery with delivered=false): learn (default, the intent-to-treat "
        "reading) folds it like any reward; ignore folds it as unobserved (it stays stored, in the report, "
        "export and evaluation outcomes)."
    ),
]


class Arm(RequestModel):
    name: Annotated[StorableStr, Field(min_length=1, max_length=100)]
    value: Annotated[
        float,
        Field(
            ge=-MAX_ABS_ARM_VALUE, le=MAX_ABS_ARM_VALUE, description="The arm value O_a (regression feature)."
        ),
    ]
    description: Annotated[StorableStr | None, Field(max_length=2000)] = None


ArmList = Annotated[list[Arm], Field(min_length=MIN_ARMS, max_length=MAX_ARMS)]
# The core's defaults, so that an experiment and a BanditConfig built without them agree.
_CORE_DEFAULTS = {name: field.default for name, field in BanditConfig.model_fields.items()}


def _unique_arm_names(arms: list[Arm] | None) -> None:
    if arms is not None and len({a.name for a in arms}) != len(arms):
        raise ValueError("arm names must be unique")


class ExperimentConfig(RequestModel):
    """The versioned part of an experiment: everything a decision depends on."""

    arms: ArmList
    strategy: StrategyConfig
    oracle: OracleConfig = _CORE_DEFAULTS["oracle"]
    forced_pulls: ForcedPulls = _CORE_DEFAULTS["forced_pulls"]
    seed: Seed = 0
    min_propensity: MinPropensity = 0.0
    pooling: PoolingField = None
    prior_refresh: PriorRefreshField = None
    undelivered: UndeliveredField = "learn"

    @model_validator(mode="after")
    def _check(self) -> ExperimentConfig:
        _unique_arm_names(self.arms)
        self.bandit_config()  # the core's own checks
        return self

    def bandit_config(self) -> BanditConfig:
        return BanditConfig(
            arm_values=tuple(a.value for a in self.arms),
            strategy=self.strategy,
            oracle=self.oracle,
            forced_pulls=self.forced_pulls,
            min_propensity=self.min_propensity,
            pooling=self.pooling,
        )


class ExperimentCreate(ExperimentConfig):
    name: Name
    description: Annotated[StorableStr | None, Field(max_length=10_000)] = None
    # Not versioned (they change no decision): the experiment's own fields, editable by PATCH.
    calendar: CalendarKind = "real"
    max_days_ahead: DaysAhead | None = None
    max_days_behind: DaysBehind | None = None


class ExperimentUpdate(RequestModel):
    """Fields to change. Changing arms, strategy, oracle, forced_pulls, seed or min_propensity creates
    a new version; arms may be renamed, revalued or appended, never removed (history refers to them
    by index). calendar and max_days_* apply at once, without a new version; max_days_* null: the
    deployment's."""

    name: Name | None = None
    description: Annotated[StorableStr | None, Field(max_length=10_000)] = None
    arms: ArmList | None = None
    strategy: StrategyConfig | None = None
    oracle: OracleConfig | None = None
    forced_pulls: ForcedPulls | None = None
    seed: Seed | None = None
    calendar: CalendarKind | None = None
    max_days_ahead: DaysAhead | None = None
    max_days_behind: DaysBehind | None = None
    min_propensity: MinPropensity | None = None
    pooling: PoolingField = None
    prior_refresh: PriorRefreshField = None
    undelivered: UndeliveredField | None = None

    @model_validator(mode="after")
    def _check(self) -> ExperimentUpdate:
        _unique_arm_names(self.arms)
        return self


class ArmOut(ResponseModel):
    index: int
    name: str
    value: float
    description: str | None = None


class ExperimentOut(ResponseModel):
    id: int
    name: str
    description: str | None
    version: int = Field(description="The current config version; new decisions use it.")
    arms: list[ArmOut]
    strategy: StrategyConfig
    oracle: OracleConfig
    forced_pulls: int
    seed: int
    calendar: CalendarKind
    max_days_ahead: int | None = Field(
        description="The experiment's own limit; null: the deployment's STRIDE_MAX_DAYS_AHEAD."
    )
    max_days_behind: int | None = Field(
        description="The experiment's own limit; null: the deployment's STRIDE_MAX_DAYS_BEHIND."
    )
    min_propensity: float = Field(description="The probability floor every decision gives every arm.")
    pooling: PoolingConfig | None = Field(description="Learning across players (null: off).")
    prior_refresh: PriorRefresh | None = Field(description="The snapshot schedule (null: manual only).")
    undelivered: Undelivered = Field(description="What learning does with an undelivered decision's reward.")
    created_at: dt.datetime
    updated_at: dt.datetime


class ExperimentList(ResponseModel):
    items: list[ExperimentOut]
    total: int
    limit: int
    offset: int


class ExperimentVersionOut(ResponseModel):
    experiment_id: int
    version: int
    arms: list[ArmOut]
    strategy: StrategyConfig
    oracle: OracleConfig
    forced_pulls: int
    seed: int
    min_propensity: float = Field(description="The probability floor every decision gives every arm.")
    pooling: PoolingConfig | None = Field(description="Learning across players (null: off).")
    prior_refresh: PriorRefresh | None = Field(description="The snapshot schedule (null: manual only).")
    undelivered: Undelivered = Field(description="What learning does with an undelivered decision's reward.")
    created_at: dt.datetime


KeyRole = Literal["admin", "manager", "analyst", "client"]


class ApiKeyCreate(RequestModel):
    label: Annotated[StorableStr | None, Field(max_length=200)] = None
    role: Literal["client", "analyst", "manager"] = Field(
        "client",
        description="client: the /players/... calls; analyst: read the study; manager: manage the "
        "experiment. A manager key issues client and analyst keys only.",
    )
    expires_at: Annotated[AwareDatetime, BeforeValidator(timestamp_text)] | None = Field(
        None,
        description="When the key stops working (ISO 8601 with a UTC offset; after now, else 422 "
        "expires_in_past); null: never. An expired key answers 401 expired_key.",
    )


class ApiKeyOut(ResponseModel):
    id: str
    prefix: str = Field(description="The public start of the key, to recognise it.")
    role: KeyRole
    experiment_id: int | None = Field(description="The experiment the key belongs to; null: every experiment.")
    label: str | None
    created_at: dt.datetime
    revoked_at: dt.datetime | None
    revoked: StrictBool
    expires_at: dt.datetime | None = Field(description="When the key stops working; null: never.")


class OwnKey(ApiKeyOut):
    """The calling key, and the operations (operationIds) its role may call."""

    operations: list[str] = Field(description="The operationIds this key's role is accepted by.")


class ApiKeyCreated(ApiKeyOut):
    key: str = Field(description="The key itself. Shown only in this response; stored hashed.")
