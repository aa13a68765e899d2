"""Shared field types for request bodies."""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, StrictInt

__all__ = ["IsoDate", "PlayerId", "RequestModel", "ResponseModel", "StorableStr", "StrictInt", "timestamp_text"]

_DATE = re.compile(r"\d{4}-\d{2}-\d{2}")


def _iso_date(value: Any) -> Any:
    # Only the calendar-date string: no timestamps, numbers or datetimes.
    if isinstance(value, dt.date) and not isinstance(value, dt.datetime):
        return value
    if not isinstance(value, str) or not _DATE.fullmatch(value):
        raise ValueError("must be a calendar date string YYYY-MM-DD")
    try:
        return dt.date.fromisoformat(value)
    except ValueError as exc:
        raise ValueError(f"invalid calendar date: {exc}") from None


def timestamp_text(value: Any) -> Any:
    """An ISO 8601 timestamp string only (pydantic would read a number as Unix seconds)."""
    if not isinstance(value, str | dt.datetime):
        raise ValueError("must be an ISO 8601 timestamp string with a UTC offset")
    return value


_UNSTORABLE = re.compile("[\x00\ud800-\udfff]")


def _storable(value: str) -> str:
    # PostgreSQL text cannot hold NUL, and a lone surrogate (legal in JSON's \\u escapes) is not
    # encodable as UTF-8 for either database: both are refused here, as a 422, not at the INSERT.
    if _UNSTORABLE.search(value):
        raise ValueError("must not contain NUL or unpaired surrogate characters")
    return value


StorableStr = Annotated[str, AfterValidator(_storable)]
"""Free text a client sends and the service stores (names, descriptions, labels)."""

IsoDate = Annotated[
    dt.date,
    BeforeValidator(_iso_date),
    Field(description="A calendar date YYYY-MM-DD.", json_schema_extra={"format": "date", "type": "string"}),
]

# Decision ids are visible ASCII (the service makes "dec_" + 32 hex digits); anything else, e.g.
# a NUL that PostgreSQL cannot even compare, is a 422 rather than a lookup.
DECISION_ID_PATTERN = r"^[!-~]{1,64}$"

PLAYER_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:@\-]{0,127}$"
PlayerId = Annotated[
    str,
    Field(
        min_length=1,
        max_length=128,
        pattern=PLAYER_ID_PATTERN,
        description="The client's id for the player: 1-128 of A-Z a-z 0-9 . _ : @ -, starting alphanumeric.",
    ),
]


class RequestModel(BaseModel):
    """Request bodies: unknown fields are errors, and non-finite floats are refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ResponseModel(BaseModel):
    model_config = ConfigDict(from_attributes=True)
