"""Prior snapshot schemas."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any

from pydantic import AwareDatetime, BeforeValidator, Field

from app.schemas.common import RequestModel, ResponseModel, timestamp_text

__all__ = ["PriorRefreshRequest", "PriorSnapshotList", "PriorSnapshotOut"]


class PriorRefreshRequest(RequestModel):
    cutoff: Annotated[AwareDatetime, BeforeValidator(timestamp_text)] | None = Field(
        None,
        description="Use the rewards logged up to this instant (with a UTC offset; not in the future). "
        "Default: now. The snapshot's period is manual:<cutoff in UTC, to the microsecond>, so the same "
        "cutoff again answers the snapshot already made (200).",
    )


class PriorSnapshotOut(ResponseModel):
    id: int = Field(description="The snapshot's id; every decision pooled with it records it (prior_snapshot_id).")
    experiment_id: int
    config_version: int = Field(description="The config version it was computed for; only its decisions use it.")
    period: str = Field(
        description="What it was made for: daily:YYYY-MM-DD (the schedule) or manual:<cutoff> (POST "
        "/experiments/{id}/priors); one snapshot per (experiment, version, period)."
    )
    cutoff: dt.datetime = Field(description="It uses the decisions made and the rewards logged up to this instant.")
    pooled: bool = Field(description="False: too few data to fit a prior; decisions using it are unpooled.")
    params: dict[str, Any] | None = Field(
        description="The core's prior (app.bandit.pooling.Prior as JSON), null when pooled is false."
    )
    players: int = Field(description="Players whose data it used.")
    observations: int = Field(description="Rewards it used.")
    created_at: dt.datetime


class PriorSnapshotList(ResponseModel):
    items: list[PriorSnapshotOut] = Field(description="Newest first.")
    total: int
    limit: int
    offset: int
