"""Schemas of the study endpoints: evaluation of candidate policies and the study report."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, StrictInt, model_validator

from app.bandit import MeanOracleConfig, OracleConfig, StrategyConfig
from app.schemas.common import RequestModel, ResponseModel, StorableStr
from app.schemas.experiments import ForcedPulls, MinPropensity

__all__ = [
    "ArmTotal",
    "Candidate",
    "CandidateResult",
    "DayReport",
    "Estimate",
    "EvaluateRequest",
    "EvaluateResponse",
    "LoggedValue",
    "StudyReport",
    "VersionReport",
]


class Candidate(RequestModel):
    """A target policy: an experiment's decision config without arms and seed (the arms are the
    experiment's). Omitted fields take the defaults an experiment gets."""

    name: Annotated[StorableStr, Field(min_length=1, max_length=100)]
    strategy: StrategyConfig
    oracle: OracleConfig = MeanOracleConfig()
    forced_pulls: ForcedPulls = 1
    min_propensity: MinPropensity = 0.0


class EvaluateRequest(RequestModel):
    candidates: Annotated[list[Candidate], Field(min_length=1, max_length=20)]
    version: Annotated[
        StrictInt | None,
        Field(ge=1, le=2**31 - 1, description="Evaluate only the decisions made with this config version "
              "(its arms are the candidates' arms); default: all decisions, with the current version's arms."),
    ] = None

    @model_validator(mode="after")
    def _unique_names(self) -> EvaluateRequest:
        if len({c.name for c in self.candidates}) != len(self.candidates):
            raise ValueError("candidate names must be unique")
        return self


class Estimate(ResponseModel):
    """An estimate of mean steps per decision, its player-clustered SE and 95 % interval; all
    null where the estimator is not identifiable (or there are no decisions)."""

    estimate: float | None
    se: float | None
    ci95: tuple[float, float] | None


class CandidateResult(ResponseModel):
    name: str
    ips: Estimate
    snips: Estimate
    dr: Estimate
    dm: Estimate = Field(description="The direct model alone (the target's oracle); needs no support.")
    ess: float | None = Field(description="Kish's effective sample size (sum w)^2 / sum w^2.")
    unsupported_share: float | None = Field(
        description="Share of decisions where the target gives probability to an arm the logging "
        "policy gave none; above 0 the IPS-type estimates are not identifiable (null)."
    )


class LoggedValue(ResponseModel):
    mean_steps: float | None
    se: float | None


class EvaluateResponse(ResponseModel):
    experiment_id: int
    version: int | None
    decisions: int = Field(description="Logged decisions with a reward and a logged distribution, evaluated.")
    players: int
    excluded_without_probabilities: int = Field(
        description="Rewarded decisions made before the distribution was logged: left out of the "
        "evaluation (their rewards still count in the target's histories)."
    )
    logged: LoggedValue
    candidates: list[CandidateResult]


class DayReport(ResponseModel):
    day: int
    decisions: int
    rewards: int
    missing_share: float
    mean_steps: float | None
    se: float | None
    arm_shares: list[float]
    min_propensity: float
    mean_propensity: float
    delivery_reports: int = Field(0, description="Decisions with a delivery report (POST .../delivery).")
    delivered: int = Field(0, description="Of those, reported delivered.")
    delivery_rate: float | None = Field(None, description="delivered / delivery_reports; null: none reported.")
    arm_delivery_rates: list[float | None] = Field(
        default_factory=list, description="The delivery rate of each arm's decisions that day (arm-index order; "
        "null: none of its decisions reported).")


class VersionReport(ResponseModel):
    version: int
    arms: list[str]
    decisions: int
    rewards: int
    days: list[DayReport]


class ArmTotal(ResponseModel):
    index: int
    name: str
    decisions: int
    rewards: int
    mean_steps: float | None
    se: float | None
    delivery_reports: int = Field(0, description="The arm's decisions with a delivery report.")
    delivered: int = Field(0, description="Of those, reported delivered.")
    delivery_rate: float | None = Field(None, description="delivered / delivery_reports; null: none reported.")


class ContextLevel(ResponseModel):
    level: str = Field(description="The level: true / false (binary), a level (categorical), a bin [a, b) of the "
                       "declared range (numeric; the last bin includes high), or missing (no value, or one the "
                       "current features do not accept).")
    decisions: int
    rewards: int
    mean_steps: float | None = Field(description="The mean reward of the level's rewarded decisions.")
    se: float | None
    arm_shares: list[float] = Field(description="Each arm's share of the level's decisions (arm-index order).")
    arm_mean_steps: list[float | None] = Field(
        description="Each arm's mean reward at this level (arm-index order; null: no reward).")


class ContextFeatureReport(ResponseModel):
    name: str
    kind: str = Field(description="numeric, binary or categorical.")
    levels: list[ContextLevel]


class StudyReport(ResponseModel):
    experiment_id: int
    name: str
    current_version: int
    players: int
    decisions: int
    rewards: int
    missing_share: float | None
    versions: list[VersionReport]
    arms: list[ArmTotal]
    context: list[ContextFeatureReport] = Field(
        default_factory=list,
        description="Per context feature of the current version (docs/context.md; empty without features), every "
        "decision of the experiment by the level of its stored context: decisions, mean reward and arm mix.")
