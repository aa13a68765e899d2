"""Realistic client faults, drawn per (player, calendar day) from the seed.

- ``skip``: the player does not show up that day: no next-arm call and no reward (the study day
  does not advance; the next visit gets the next study day).
- ``drop``: the player gets a decision but the day's reward never arrives.
- ``late``: the day's reward is posted one calendar day late, after the next day's next-arm call
  (so that decision is made without it); a late reward of the last day is posted after it.
- ``retry``: next-arm is asked twice for the same date; the second answer must be identical.
- ``duplicate``: the reward is posted twice; the second post must be an idempotent 200.

A day draws its faults independently; ``skip`` overrides the others, and ``drop`` overrides
``late`` and ``duplicate``. The plan depends only on (seed, rates, player index, day), not on the
cell, so every cell of a run sees the same faults.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["FaultPlan", "Faults"]

_FAULT_STREAM = 0xFA17  # keeps the fault draws apart from the simulators' seed sequences

BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Faults:
    """Per-day probabilities of each fault, in [0, 1]."""

    skip: float = 0.0
    drop: float = 0.0
    late: float = 0.0
    retry: float = 0.0
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("skip", "drop", "late", "retry", "duplicate"):
            rate = getattr(self, name)
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"{name} rate must be in [0, 1], got {rate}")

    @property
    def any(self) -> bool:
        return any((self.skip, self.drop, self.late, self.retry, self.duplicate))

    @property
    def changes_decisions(self) -> bool:
        """Whether the service knows less at decision time than without faults."""
        return bool(self.skip or self.drop or self.late)

    def plan(self, seed: int, n_players: int, horizon: int) -> FaultPlan:
        rng = np.random.default_rng(np.random.SeedSequence([seed, _FAULT_STREAM]))
        u = rng.random((5, horizon, n_players))
        skip = u[0] < self.skip
        drop = (u[1] < self.drop) & ~skip
        late = (u[2] < self.late) & ~skip & ~drop
        retry = (u[3] < self.retry) & ~skip
        duplicate = (u[4] < self.duplicate) & ~skip & ~drop
        return FaultPlan(skip, drop, late, retry, duplicate)


@dataclass(frozen=True)
class FaultPlan:
    """Boolean arrays of shape (horizon, n_players), indexed [calendar day - 1, player index]."""

    skip: BoolArray
    drop: BoolArray
    late: BoolArray
    retry: BoolArray
    duplicate: BoolArray

    def counts(self) -> dict[str, int]:
        return {name: int(getattr(self, name).sum()) for name in ("skip", "drop", "late", "retry", "duplicate")}
