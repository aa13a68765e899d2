"""The periods of prior snapshots: the schedule's (``daily:YYYY-MM-DD``, cut-off at that day's
H:00 UTC) and a manual refresh's (``manual:<cut-off, ISO 8601 UTC, microseconds>``)."""

from __future__ import annotations

import datetime as dt

from app.schemas.experiments import PriorRefresh

__all__ = ["manual_period", "scheduled_period"]

_PERIOD_MAX = 64


# --- periods -------------------------------------------------------------------------------------


def scheduled_period(schedule: PriorRefresh, now: dt.datetime) -> tuple[str, dt.datetime]:
    """The schedule's current period at ``now`` and its cut-off: the latest day D whose
    ``D daily_at_utc_hour:00 UTC`` is not after now; key ``daily:D``, cut-off that instant."""
    now = now.astimezone(dt.UTC)
    hour = schedule.daily_at_utc_hour
    day = now.date() if now.hour >= hour else now.date() - dt.timedelta(days=1)
    cutoff = dt.datetime(day.year, day.month, day.day, hour, tzinfo=dt.UTC)
    return f"daily:{day.isoformat()}", cutoff


def manual_period(cutoff: dt.datetime) -> str:
    """A manual refresh's key: its cut-off in UTC to the microsecond (the same cut-off, the same
    period: a retried refresh answers the snapshot already made)."""
    return "manual:" + cutoff.astimezone(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
