"""Audit log schemas."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import Field

from app.schemas.common import ResponseModel

__all__ = ["AUDIT_ACTIONS", "AuditAction", "AuditEntryOut", "AuditPage"]

AuditAction = Literal[
    "experiment.create", "experiment.update", "key.create", "key.revoke", "decision.void", "prior.refresh"
]
AUDIT_ACTIONS: tuple[str, ...] = AuditAction.__args__  # type: ignore[attr-defined]


class AuditEntryOut(ResponseModel):
    id: int = Field(description="Increasing in the order the writes committed in; page with after_id.")
    at: dt.datetime = Field(description="When the write was made (the service's clock, UTC).")
    experiment_id: int | None
    key_id: str = Field(
        description="The id of the key that made the write; STRIDE_ADMIN_KEY for the deployment's "
        "admin key from the environment, cli for the command line (python -m app.cli)."
    )
    role: str = Field(description="The key's role when it made the write.")
    action: AuditAction
    object_id: str | None = Field(
        description="What was written: the experiment id (experiment.*), the key id (key.*), the "
        "decision id (decision.void), the snapshot id (prior.refresh)."
    )
    version_before: int | None = Field(description="The experiment's config version before the write.")
    version_after: int | None = Field(description="The experiment's config version after the write.")
    changed: bool = Field(
        description="False for a request that succeeded without changing anything (an update with "
        "the values already stored, a revocation of a revoked key, a decision voided already, a "
        "refresh answering an existing snapshot)."
    )
    detail: dict[str, Any] = Field(
        description="Facts of the write: e.g. the fields an update gave, a new key's role and "
        "expiry, a void's player and reason, a snapshot's period."
    )


class AuditPage(ResponseModel):
    items: list[AuditEntryOut]
    total: int = Field(description="The experiment's rows in all.")
    next_after_id: int | None = Field(description="Pass as after_id for the next page; null: no more rows.")
