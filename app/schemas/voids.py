"""Schemas of voiding a decision (admin)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated

from pydantic import Field

from app.schemas.common import RequestModel, ResponseModel, StorableStr
from app.schemas.players import DecisionOut

__all__ = ["VoidRequest", "VoidedDecisionOut"]


class VoidRequest(RequestModel):
    reason: Annotated[StorableStr | None, Field(max_length=2000, description="Why, for the audit record.")] = None


class VoidedDecisionOut(ResponseModel):
    decision: DecisionOut = Field(description="The decision as it was when it was voided.")
    voided_at: dt.datetime
    voided_by: str = Field(
        description="The admin key that voided it: its id, or STRIDE_ADMIN_KEY for the deployment's key."
    )
    reason: str | None = None
