"""The load generator's options and its study calendar."""

from __future__ import annotations

import datetime as dt
import sys
from dataclasses import dataclass

__all__ = ["HORIZON", "START", "LoadOptions", "log"]

START = dt.date(2026, 1, 1)
HORIZON = 70


@dataclass(frozen=True)
class LoadOptions:
    duration: float = 30.0
    step_duration: float = 3.0
    start_rate: float = 50.0
    max_rate: float = 5000.0
    ramp_factor: float = 1.5
    refine: int = 2
    sustain_fraction: float = 0.5
    overload: tuple[float, ...] = (2.0, 4.0)
    players: int = 2000
    connections: int = 1024
    generators: int = 1
    timeout: float = 10.0
    keep_up_p99_ms: float = 1000.0
    max_in_flight: int = 20_000
    warmup: float = 2.0
    progress: bool = True

    def __post_init__(self) -> None:
        if self.duration <= 0 or self.step_duration <= 0 or self.start_rate <= 0 or self.max_rate < self.start_rate:
            raise ValueError("durations and rates must be positive, max_rate >= start_rate")
        if self.ramp_factor <= 1.0 or not 0 < self.sustain_fraction <= 1.0:
            raise ValueError("ramp_factor > 1 and 0 < sustain_fraction <= 1")
        if self.generators < 0 or self.connections < max(1, self.generators) or self.players < max(1, self.generators):
            raise ValueError("generators >= 0, and at least one connection and one player per generator")
        if isinstance(self.overload, int | float):  # a single multiple
            object.__setattr__(self, "overload", (float(self.overload),) if self.overload > 0 else ())
        object.__setattr__(self, "overload", tuple(float(m) for m in self.overload if m > 0))


def log(o: LoadOptions, text: str) -> None:
    if o.progress:
        print(text, file=sys.stderr, flush=True)
