"""The paper's two step simulators (Section III) and the three arms of its Table 2.

A simulator produces, for every run i and day t, a *base step count* S[t, i] and an *adjustment
uniform* U[t, i] in [0, 1). When a strategy pulls arm a on day t the reward is

    rho = S * (1 + r),   r = low_a + (high_a - low_a) * U          (Eq. 7, r ~ U[low_a, high_a])

rounded to an integer step count by default (the service stores integer steps). Both streams are
independent of the arm pulled, so every strategy run against one (simulator, seed) sees the same
numbers (common random numbers).

Randomness contract: run ids are grouped in fixed blocks of ``BLOCK`` ids; block b of a simulator
is generated, vectorised, from ``SeedSequence([seed, simulator.code, b])`` alone. The streams of
run i therefore depend only on (seed, simulator, reading, i), never on the chunk, batch or worker
that asks for them. Arrays are time-major: shape (horizon, n_runs).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

__all__ = [
    "ARM_HIGH",
    "ARM_LOW",
    "ARM_NAMES",
    "ARM_VALUES",
    "BLOCK",
    "BURN_IN",
    "GAMMA_SCALE",
    "GAMMA_SHAPE",
    "HORIZON",
    "PATTERN_BETA",
    "PATTERN_C",
    "PATTERN_NOISE_SCALE",
    "PATTERN_NOISE_SHAPE",
    "Reading",
    "Simulator",
    "SimulatorName",
    "ar_process",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

BLOCK = 4096
HORIZON = 70

# Table 2: oracle value O_a and adjustment range [low, high] of arms A, B, C.
ARM_NAMES = ("A", "B", "C")
ARM_VALUES = (-0.2, -0.1, 0.0)
ARM_LOW = np.array([-0.2, -0.1, 0.0])
ARM_HIGH = np.array([0.0, 0.1, 0.2])

# Section III-A/B: the fitted Gamma, and the pattern simulator's AR(7) process (Eq. 5).
GAMMA_SHAPE = 2.8
GAMMA_SCALE = 3100.0
PATTERN_C = -3000.0
PATTERN_BETA = (0.2599, 0.0984, 0.0851, 0.1337, 0.0, 0.1300, 0.1833)  # lags 1..7
PATTERN_NOISE_SHAPE = 1.1
PATTERN_NOISE_SCALE = 3500.0

# Days of the AR process discarded before a run's first day under the "window" reading: started
# from Gamma(2.8, 3100) primes, a run's 70-day window reaches the stationary mean within one
# standard error after 50 burn-in days (docs/reproduction.md, `python -m sim burnin`); 150 leave a
# margin of 3x at a small CPU cost.
BURN_IN = 150

SimulatorName = Literal["stationary", "pattern"]
Reading = Literal["window", "literal"]

_LAGS = len(PATTERN_BETA)
_CODES = {("stationary", "window"): 1, ("stationary", "literal"): 1, ("pattern", "window"): 2,
          ("pattern", "literal"): 3}
_STREAM_CODE = 100  # a single long stream of the AR process (Table 1), apart from the run blocks


def ar_process(prime: FloatArray, noise: FloatArray, rng: np.random.Generator) -> FloatArray:
    """The AR(7) recursion of Eq. (5), vectorised over runs.

    ``prime``: shape (7, n), the seven days before the first generated one (oldest first).
    ``noise``: shape (T, n), pre-drawn g ~ Gamma(1.1, 3500); a day whose S_t would be negative
    is discarded and its g drawn again from ``rng`` until S_t >= 0.
    Returns S for the T generated days, shape (T, n). Lags are base steps, not rewards.
    """
    n_days, n = noise.shape
    s = np.empty((_LAGS + n_days, n))
    s[:_LAGS] = prime
    beta = [(i + 1, b) for i, b in enumerate(PATTERN_BETA) if b != 0.0]
    for t in range(_LAGS, _LAGS + n_days):
        det = np.full(n, PATTERN_C)
        for lag, b in beta:
            det += b * s[t - lag]
        day = det + noise[t - _LAGS]
        neg = np.flatnonzero(day < 0.0)
        while neg.size:
            day[neg] = det[neg] + rng.gamma(PATTERN_NOISE_SHAPE, PATTERN_NOISE_SCALE, neg.size)
            neg = neg[day[neg] < 0.0]
        s[t] = day
    return s[_LAGS:]


@dataclass(frozen=True)
class Simulator:
    """One of the paper's step simulators.

    ``name``: "stationary" (S ~ Gamma(2.8, 3100) i.i.d.) or "pattern" (the AR(7) process).
    ``reading`` (pattern only): "window" - each run's days are a window of a long stationary
    stream (``burn_in`` AR days are run, and discarded, after Gamma primes); "literal" - days
    1-7 of every run are Gamma(2.8, 3100) draws and the AR process starts on day 8.
    ``integer``: round rewards to whole steps (the service stores integers).
    """

    name: SimulatorName
    reading: Reading = "window"
    integer: bool = True
    horizon: int = HORIZON
    burn_in: int = BURN_IN

    def __post_init__(self) -> None:
        if (self.name, self.reading) not in _CODES:
            raise ValueError(f"unknown simulator {self.name!r} / reading {self.reading!r}")
        if self.horizon < 1 or self.burn_in < 0:
            raise ValueError("horizon must be >= 1 and burn_in >= 0")

    @property
    def code(self) -> int:
        """The simulator's part of the block seed; the stationary simulator has no reading."""
        return _CODES[(self.name, self.reading)]

    # --- streams -------------------------------------------------------------------------------

    def block(self, seed: int, b: int) -> tuple[FloatArray, FloatArray]:
        """Base steps and adjustment uniforms of run ids [b*BLOCK, (b+1)*BLOCK), shapes (h, BLOCK)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, self.code, b]))
        h = self.horizon
        adjust = rng.random((h, BLOCK))
        if self.name == "stationary":
            return rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, (h, BLOCK)), adjust
        prime = rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, (_LAGS, BLOCK))
        if self.reading == "literal":
            ar_days = max(h - _LAGS, 0)
            noise = rng.gamma(PATTERN_NOISE_SHAPE, PATTERN_NOISE_SCALE, (ar_days, BLOCK))
            steps = np.concatenate([prime, ar_process(prime, noise, rng)])[:h]
            return steps, adjust
        noise = rng.gamma(PATTERN_NOISE_SHAPE, PATTERN_NOISE_SCALE, (self.burn_in + h, BLOCK))
        return ar_process(prime, noise, rng)[self.burn_in :], adjust

    def streams(self, seed: int, run_ids: Sequence[int] | IntArray) -> tuple[FloatArray, FloatArray]:
        """Base steps and adjustment uniforms of the given runs, shapes (h, n), in the given order.

        Generates every block the ids touch (each once) and gathers the runs from them (slices
        them, for a contiguous range).
        """
        ids = np.asarray(run_ids, dtype=np.int64)
        if ids.size and ids.min() < 0:
            raise ValueError("run ids are non-negative")
        if ids.size > 1 and (np.diff(ids) == 1).all():
            return self.range_streams(seed, int(ids[0]), ids.size)
        steps = np.empty((self.horizon, ids.size))
        adjust = np.empty((self.horizon, ids.size))
        blocks = ids // BLOCK
        for b in np.unique(blocks):
            sel = np.flatnonzero(blocks == b)
            s, u = self.block(seed, int(b))
            steps[:, sel] = s[:, ids[sel] - b * BLOCK]
            adjust[:, sel] = u[:, ids[sel] - b * BLOCK]
        return steps, adjust

    def range_streams(self, seed: int, first: int, n: int) -> tuple[FloatArray, FloatArray]:
        """``streams`` for the contiguous runs [first, first + n), by slicing whole blocks."""
        if first < 0 or n < 0:
            raise ValueError("run ids are non-negative")
        lo, hi = first // BLOCK, -(-(first + n) // BLOCK)
        blocks = [self.block(seed, b) for b in range(lo, hi)]
        cut = slice(first - lo * BLOCK, first - lo * BLOCK + n)
        if len(blocks) == 1:
            return blocks[0][0][:, cut].copy(), blocks[0][1][:, cut].copy()
        steps = np.concatenate([s for s, _ in blocks], axis=1)[:, cut]
        adjust = np.concatenate([u for _, u in blocks], axis=1)[:, cut]
        return np.ascontiguousarray(steps), np.ascontiguousarray(adjust)

    def stream(self, seed: int, days: int) -> FloatArray:
        """One long series of base steps, shape (days,): the stationary simulator's i.i.d. draws,
        or the AR process after Gamma primes and ``burn_in`` discarded days (Table 1's stream)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, _STREAM_CODE + self.code]))
        if self.name == "stationary":
            return rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, days)
        prime = rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, (_LAGS, 1))
        noise = rng.gamma(PATTERN_NOISE_SHAPE, PATTERN_NOISE_SCALE, (self.burn_in + days, 1))
        return ar_process(prime, noise, rng)[self.burn_in :, 0]

    # --- rewards -------------------------------------------------------------------------------

    def rewards(self, steps: FloatArray, adjust: FloatArray, arms: IntArray) -> FloatArray:
        """Eq. (7) for one day: ``S * (1 + r)``, r = low + (high - low) * U of the pulled arms."""
        low = ARM_LOW[arms]
        r = low + (ARM_HIGH[arms] - low) * adjust
        reward = steps * (1.0 + r)
        return np.rint(reward) if self.integer else reward
