"""Which dates next-arm accepts for a new decision: the plausible-date window of an experiment.

On the real calendar (the default) a new decision's date must lie between the experiment's
creation date minus ``max_days_behind`` and today in UTC plus ``max_days_ahead`` (the
experiment's values, or the deployment's ``STRIDE_MAX_DAYS_*`` where it has none). A date
outside is almost certainly a typo or a broken clock, and once decided it would lock the player
out (every later real date is "before the latest decision"). A virtual calendar (simulations,
replays, load tests) accepts every date. The rule is read with the client key and cached with it
(``app.services.keys``), so checking it costs two date comparisons and no query.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from typing import Literal

from app.services.errors import Invalid

__all__ = ["Calendar", "DateRule", "DateWindow"]

Calendar = Literal["real", "virtual"]


def _shift(day: dt.date, days: int) -> dt.date:
    try:
        return day + dt.timedelta(days=days)
    except OverflowError:  # past year 1 or 9999: the window is open on that side
        return dt.date.max if days > 0 else dt.date.min


@dataclass(frozen=True, slots=True)
class DateWindow:
    """The dates accepted for a new decision, both ends included."""

    earliest: dt.date
    latest: dt.date

    def __contains__(self, day: dt.date) -> bool:
        return self.earliest <= day <= self.latest

    def refusal(self, day: dt.date) -> Invalid:
        return Invalid(
            f"date {day.isoformat()} is outside the dates this experiment accepts for a new decision: "
            f"{self.earliest.isoformat()} to {self.latest.isoformat()} (its creation date minus "
            "max_days_behind to today in UTC plus max_days_ahead); check the date and the device's clock",
            code="date_out_of_range",
            title="Date out of range",
            earliest_date=self.earliest.isoformat(),
            latest_date=self.latest.isoformat(),
        )


@dataclass(frozen=True, slots=True)
class DateRule:
    """An experiment's date rule: its calendar, creation date (UTC) and day limits (None: the
    deployment's)."""

    calendar: Calendar
    created: dt.date
    max_days_ahead: int | None = None
    max_days_behind: int | None = None

    @classmethod
    def of(
        cls, calendar: str, created_at: dt.datetime, max_days_ahead: int | None, max_days_behind: int | None
    ) -> DateRule:
        return cls(
            "virtual" if calendar == "virtual" else "real",
            created_at.astimezone(dt.UTC).date(),
            max_days_ahead,
            max_days_behind,
        )

    def window(self, today: dt.date, default_ahead: int, default_behind: int) -> DateWindow | None:
        """The accepted dates on ``today`` (UTC); None on a virtual calendar (every date)."""
        if self.calendar == "virtual":
            return None
        ahead = default_ahead if self.max_days_ahead is None else self.max_days_ahead
        behind = default_behind if self.max_days_behind is None else self.max_days_behind
        return DateWindow(_shift(self.created, -behind), _shift(today, ahead))
