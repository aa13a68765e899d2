"""A player's decision log as the bandit folds it: ``PlayerLog`` (column by column) of ``LogRow``."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, overload

__all__ = ["LogRow", "PlayerLog"]


@dataclass(frozen=True)
class LogRow:
    """What a decision needs of each earlier decision."""

    day: int
    date: dt.date
    arm_index: int
    steps: int | None
    delivered: bool | None = None  # None: not reported


class PlayerLog(Sequence[LogRow]):
    """A player's decisions in day order, held column by column: the log a decision is made from.

    ``log[i]`` is a ``LogRow``; ``arms`` and ``steps`` are the columns the bandit folds, with no
    object per row, and a date is converted from the driver's value only when it is read (the
    service reads the latest one; the rest only for a replayed earlier date), which is far
    cheaper than an object per row (docs/benchmarks.md).
    """

    __slots__ = ("_dates", "_to_date", "arms", "contexts", "days", "delivered", "ids", "steps")

    def __init__(
        self,
        days: Sequence[int],
        dates: Sequence[Any],
        arms: Sequence[int],
        steps: Sequence[int | None],
        to_date: Any = None,
        ids: Sequence[str] = (),
        delivered: Sequence[bool | None] = (),
        contexts: Sequence[str | None] = (),
    ) -> None:
        self.days, self._dates, self.arms, self.steps = days, dates, arms, steps
        # whether each decision was delivered (None: not reported); empty: none reported
        self.delivered = delivered
        self._to_date = to_date  # the driver value -> dt.date processor, None if already dates
        self.ids = ids  # the decisions' ids (where read): the last one guards the next insert
        # each decision's context (JSON text, None: none sent); empty: none has one
        self.contexts = contexts

    @property
    def last_id(self) -> str | None:
        return self.ids[-1] if self.ids else None

    @classmethod
    def of(cls, rows: Iterable[LogRow]) -> PlayerLog:
        rows = list(rows)
        return cls(
            [r.day for r in rows], [r.date for r in rows], [r.arm_index for r in rows], [r.steps for r in rows],
            delivered=[r.delivered for r in rows],
        )

    def delivery(self, i: int) -> bool | None:
        """Whether decision ``i`` was delivered (None: not reported)."""
        return self.delivered[i] if self.delivered else None

    def date(self, i: int) -> dt.date:
        value = self._dates[i]
        return value if self._to_date is None else self._to_date(value)  # type: ignore[no-any-return]

    def __len__(self) -> int:
        return len(self.days)

    @overload
    def __getitem__(self, i: int) -> LogRow: ...
    @overload
    def __getitem__(self, i: slice) -> list[LogRow]: ...
    def __getitem__(self, i: int | slice) -> LogRow | list[LogRow]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        return LogRow(self.days[i], self.date(i), self.arms[i], self.steps[i], self.delivery(i))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, PlayerLog | list | tuple):
            return list(self) == list(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"PlayerLog({list(self)!r})"


_EMPTY_LOG = PlayerLog((), (), (), ())
