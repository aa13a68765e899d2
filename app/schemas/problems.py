"""RFC 9457 problem details, the body of every error response."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Problem", "ValidationIssue"]


class ValidationIssue(BaseModel):
    loc: list[str | int] = Field(description="Where: e.g. ['body', 'steps'] or ['path', 'player_id'].")
    msg: str
    type: str = Field(description="Pydantic's error type, e.g. 'int_type', 'greater_than_equal'.")


class Problem(BaseModel):
    """An error, as ``application/problem+json``. ``code`` is stable and machine-readable."""

    model_config = ConfigDict(
        extra="allow",
        json_schema_extra={
            "example": {
                "type": "urn:stride:problem:reward_conflict",
                "title": "Reward conflict",
                "status": 409,
                "detail": "decision dec_... already has steps=4200; send replace=true to overwrite",
                "code": "reward_conflict",
            }
        },
    )

    type: str = Field(description="A URI naming the problem type.")
    title: str
    status: int
    detail: str | None = None
    instance: str | None = Field(None, description="The request path.")
    code: str = Field(description="Stable snake_case error code.")
    errors: list[ValidationIssue] | None = Field(
        None, description="Validation errors (code validation_error)."
    )

    def as_dict(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)
