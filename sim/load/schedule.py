"""Which player and date each cycle visits (see ``Schedule``)."""

from __future__ import annotations

import datetime as dt
from collections import deque
from dataclasses import dataclass

from sim.load.options import HORIZON, START

__all__ = ["Schedule", "Visit"]


@dataclass(frozen=True)
class Visit:
    slot: int
    generation: int
    day: int  # 0-based day of the player's study
    player: str
    date: str


class Schedule:
    """Which player and date each cycle visits: never two cycles of one player in flight.

    ``take()`` gives the free slot that has waited longest (a new slot if none is free) at its
    next date; ``done(visit, reusable)`` frees it. A slot's date advances one day per visit; after
    ``horizon`` days, or when the visit is not ``reusable`` (the server's state is unknown), the
    slot gets the next generation: a new player id, from day 0.
    """

    def __init__(self, players: int, prefix: str, horizon: int = HORIZON, start: dt.date = START) -> None:
        if players < 1 or horizon < 1:
            raise ValueError("players >= 1 and horizon >= 1")
        self.prefix, self.horizon = prefix, horizon
        self._dates = [(start + dt.timedelta(days=d)).isoformat() for d in range(horizon)]
        self._free: deque[int] = deque(range(players))
        self._state: dict[int, tuple[int, int]] = {}  # slot -> (generation, day) of its next visit
        self._busy: dict[int, Visit] = {}
        self.slots = players
        self.retired = 0

    @property
    def in_flight(self) -> int:
        return len(self._busy)

    def take(self) -> Visit:
        if self._free:
            slot = self._free.popleft()
        else:
            slot, self.slots = self.slots, self.slots + 1
        generation, day = self._state.get(slot, (0, 0))
        visit = self._busy[slot] = Visit(slot, generation, day, f"{self.prefix}g{generation}s{slot}",
                                         self._dates[day])
        return visit

    def done(self, visit: Visit, reusable: bool = True) -> None:
        if self._busy.get(visit.slot) != visit:
            raise ValueError(f"{visit} is not in flight")
        del self._busy[visit.slot]
        generation, day = visit.generation, visit.day + 1
        if not reusable:
            self.retired += 1
        if day >= self.horizon or not reusable:
            generation, day = generation + 1, 0
        self._state[visit.slot] = (generation, day)
        self._free.append(visit.slot)
