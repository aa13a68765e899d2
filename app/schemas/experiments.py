"""Experiment, version and key schemas. Strategy and oracle configs are the core's own unions."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import Field, StrictBool, StrictInt, model_validator

from app.bandit import BanditConfig, MeanOracleConfig, OracleConfig, StrategyConfig
from app.schemas.common import RequestModel, ResponseModel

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
]

Name = Annotated[str, Field(min_length=1, max_length=200)]
Seed = Annotated[StrictInt, Field(ge=0, lt=2**63, description="Seed of the decision randomness.")]
ForcedPulls = Annotated[
    StrictInt,
    Field(ge=0, le=1000, description="Pulls of every arm (in random order) before the strategy engages."),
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


class Arm(RequestModel):
    name: Annotated[str, Field(min_length=1, max_length=100)]
    value: Annotated[float, Field(ge=-1e9, le=1e9, description="The arm value O_a (regression feature).")]
    description: Annotated[str | None, Field(max_length=2000)] = None


ArmList = Annotated[list[Arm], Field(min_length=2, max_length=64)]


def _unique_arm_names(arms: list[Arm] | None) -> None:
    if arms is not None and len({a.name for a in arms}) != len(arms):
        raise ValueError("arm names must be unique")


class ExperimentConfig(RequestModel):
    """The versioned part of an experiment: everything a decision depends on."""

    arms: ArmList
    strategy: StrategyConfig
    oracle: OracleConfig = MeanOracleConfig()
    forced_pulls: ForcedPulls = 1
    seed: Seed = 0
    min_propensity: MinPropensity = 0.0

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
        )


class ExperimentCreate(ExperimentConfig):
    name: Name
    description: Annotated[str | None, Field(max_length=10_000)] = None


class ExperimentUpdate(RequestModel):
    """Fields to change. Changing arms, strategy, oracle, forced_pulls, seed or min_propensity creates
    a new version; arms may be renamed, revalued or appended, never removed (history refers to them
    by index)."""

    name: Name | None = None
    description: Annotated[str | None, Field(max_length=10_000)] = None
    arms: ArmList | None = None
    strategy: StrategyConfig | None = None
    oracle: OracleConfig | None = None
    forced_pulls: ForcedPulls | None = None
    seed: Seed | None = None
    min_propensity: MinPropensity | None = None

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
    min_propensity: float = Field(description="The probability floor every decision gives every arm.")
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
    created_at: dt.datetime


class ApiKeyCreate(RequestModel):
    label: Annotated[str | None, Field(max_length=200)] = None


class ApiKeyOut(ResponseModel):
    id: str
    prefix: str = Field(description="The public start of the key, to recognise it.")
    role: Literal["admin", "client"]
    experiment_id: int | None
    label: str | None
    created_at: dt.datetime
    revoked_at: dt.datetime | None
    revoked: StrictBool


class ApiKeyCreated(ApiKeyOut):
    key: str = Field(description="The key itself. Shown only in this response; stored hashed.")
