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

Heterogeneous players (``heterogeneity`` h > 0): player (run) i's adjustment range of arm a is
shifted by its own d_ia ~ U(-h, h), independent over players and arms and constant over the
run's days, so that r ~ U[low_a + d_ia, high_a + d_ia] and player i's mean reward of arm a is
E[S] (1 + (low_a + high_a) / 2 + d_ia). The arms' mean adjustments are 0.1 apart, so for
h >= 0.05 some players' best arm is not C (at h = 0.2 about a third of them). The shifts of
block b come from ``SeedSequence([seed, simulator.code, b, SHIFT_STREAM])``, a stream of their
own: the base steps and adjustments do not depend on h, and h = 0 is the paper's simulator bit
for bit (no shift is applied at all). The shifts are h * (2 u - 1) of the same uniforms u for
every h, so the values of h share their random numbers too.

The day's context (``context``, a ``sim.context.ContextModel``; None is the paper's simulator bit
for bit): a weekend indicator, a weather value and rain per run and day, from a stream of their
own (``CONTEXT_STREAM``), scale the base steps ``streams`` returns and move the arms' ranges
(``moderation``); ``best_arms_by_day`` is then the per-context best arm. sim/context.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from sim.context import CONTEXT_STREAM, ContextModel, DayContexts

__all__ = [
    "ARM_HIGH",
    "ARM_LOW",
    "ARM_NAMES",
    "ARM_VALUES",
    "BLOCK",
    "BURN_IN",
    "CONTEXT_STREAM",
    "GAMMA_SCALE",
    "GAMMA_SHAPE",
    "HORIZON",
    "PATTERN_BETA",
    "PATTERN_C",
    "PATTERN_NOISE_SCALE",
    "PATTERN_NOISE_SHAPE",
    "SHIFT_STREAM",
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
# from Gamma(2.8, 3100) primes, a run's 70-day window is indistinguishable from the stationary one
# after about 50 burn-in days (`python -m sim burnin`, docs/reproduction.md); 150 leave a margin of
# three times that at a small CPU cost.
BURN_IN = 150

SimulatorName = Literal["stationary", "pattern"]
Reading = Literal["window", "literal"]

_LAGS = len(PATTERN_BETA)
_CODES = {("stationary", "window"): 1, ("stationary", "literal"): 1, ("pattern", "window"): 2,
          ("pattern", "literal"): 3}
_STREAM_CODE = 100  # a single long stream of the AR process (Table 1), apart from the run blocks
SHIFT_STREAM = 1  # the per-player arm shifts' entry of a block's SeedSequence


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
    ``heterogeneity``: h >= 0, the half-width of each player's per-arm shift of the adjustment
    range (see the module docstring); 0 is the paper's simulator.
    ``context``: the day's context model (sim/context.py); None is the paper's simulator.
    """

    name: SimulatorName
    reading: Reading = "window"
    integer: bool = True
    horizon: int = HORIZON
    burn_in: int = BURN_IN
    heterogeneity: float = 0.0
    context: ContextModel | None = None

    def __post_init__(self) -> None:
        if (self.name, self.reading) not in _CODES:
            raise ValueError(f"unknown simulator {self.name!r} / reading {self.reading!r}")
        if self.horizon < 1 or self.burn_in < 0:
            raise ValueError("horizon must be >= 1 and burn_in >= 0")
        if not 0.0 <= self.heterogeneity <= 1.0:
            raise ValueError("heterogeneity must lie in [0, 1]")
        if self.context is not None and len(self.context.weekend_moderation) != len(ARM_NAMES):
            raise ValueError("the context model needs one moderation per arm")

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
        return self._in_context(seed, ids, steps), adjust

    def range_streams(self, seed: int, first: int, n: int) -> tuple[FloatArray, FloatArray]:
        """``streams`` for the contiguous runs [first, first + n), by slicing whole blocks."""
        if first < 0 or n < 0:
            raise ValueError("run ids are non-negative")
        lo, hi = first // BLOCK, -(-(first + n) // BLOCK)
        blocks = [self.block(seed, b) for b in range(lo, hi)]
        cut = slice(first - lo * BLOCK, first - lo * BLOCK + n)
        ids = np.arange(first, first + n, dtype=np.int64)
        if len(blocks) == 1:
            return self._in_context(seed, ids, blocks[0][0][:, cut].copy()), blocks[0][1][:, cut].copy()
        steps = np.concatenate([s for s, _ in blocks], axis=1)[:, cut]
        adjust = np.concatenate([u for _, u in blocks], axis=1)[:, cut]
        return self._in_context(seed, ids, np.ascontiguousarray(steps)), np.ascontiguousarray(adjust)

    def _in_context(self, seed: int, ids: IntArray, steps: FloatArray) -> FloatArray:
        """The base steps scaled by the day's context factor (unchanged without a context model)."""
        if self.context is None:
            return steps
        ctx = self.contexts(seed, ids)
        assert ctx is not None
        return steps * self.context.step_factor(ctx)

    def contexts(self, seed: int, run_ids: Sequence[int] | IntArray) -> DayContexts | None:
        """The raw context values of the given runs, (h, n) per feature, in the given order; None
        without a context model (sim/context.py)."""
        if self.context is None:
            return None
        ids = np.asarray(run_ids, dtype=np.int64)
        if ids.size and ids.min() < 0:
            raise ValueError("run ids are non-negative")
        h = self.horizon
        weekend, rain = np.empty((h, ids.size), dtype=bool), np.empty((h, ids.size), dtype=bool)
        weather, kappa = np.empty((h, ids.size)), np.empty(ids.size)
        blocks = ids // BLOCK
        for b in np.unique(blocks):
            sel = np.flatnonzero(blocks == b)
            rng = np.random.default_rng(np.random.SeedSequence([seed, self.code, int(b), CONTEXT_STREAM]))
            c = self.context.block(rng, h, BLOCK)
            at = ids[sel] - b * BLOCK
            weekend[:, sel], weather[:, sel], rain[:, sel], kappa[sel] = (
                c.weekend[:, at], c.weather[:, at], c.rain[:, at], c.kappa[at])
        return DayContexts(weekend, weather, rain, kappa)

    def moderation(self, ctx: DayContexts | None) -> FloatArray | None:
        """Each run's per-arm range shift by the day's context (h, n, K); None without context."""
        return None if self.context is None or ctx is None else self.context.moderation(ctx)

    def stream(self, seed: int, days: int) -> FloatArray:
        """One long series of base steps, shape (days,): the stationary simulator's i.i.d. draws,
        or the AR process after Gamma primes and ``burn_in`` discarded days (Table 1's stream)."""
        rng = np.random.default_rng(np.random.SeedSequence([seed, _STREAM_CODE + self.code]))
        if self.name == "stationary":
            return rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, days)
        prime = rng.gamma(GAMMA_SHAPE, GAMMA_SCALE, (_LAGS, 1))
        noise = rng.gamma(PATTERN_NOISE_SHAPE, PATTERN_NOISE_SCALE, (self.burn_in + days, 1))
        return ar_process(prime, noise, rng)[self.burn_in :, 0]

    def shifts(self, seed: int, run_ids: Sequence[int] | IntArray) -> FloatArray | None:
        """Each run's per-arm shift d_ia, shape (n, K), in the given order; None when h = 0."""
        if self.heterogeneity == 0.0:
            return None
        ids = np.asarray(run_ids, dtype=np.int64)
        if ids.size and ids.min() < 0:
            raise ValueError("run ids are non-negative")
        out = np.empty((ids.size, len(ARM_NAMES)))
        blocks = ids // BLOCK
        for b in np.unique(blocks):
            sel = np.flatnonzero(blocks == b)
            rng = np.random.default_rng(np.random.SeedSequence([seed, self.code, int(b), SHIFT_STREAM]))
            u = rng.random((BLOCK, len(ARM_NAMES)))
            out[sel] = self.heterogeneity * (2.0 * u[ids[sel] - b * BLOCK] - 1.0)
        return out

    def best_arms(self, shifts: FloatArray | None, n: int) -> IntArray:
        """Each run's best arm (highest expected reward), shape (n,): C for all when h = 0."""
        centre = (ARM_LOW + ARM_HIGH) / 2
        if shifts is None:
            return np.full(n, int(np.argmax(centre)), dtype=np.int64)
        return np.argmax(centre + shifts, axis=1).astype(np.int64)

    def best_arms_by_day(self, shifts: FloatArray | None, moderation: FloatArray | None, n: int) -> IntArray:
        """Each run's best arm on each day given the day's context, shape (h, n): the arm with the
        highest expected reward (the context's step factor is common to the arms, so only the
        range's centre, the player's shift and the day's moderation count)."""
        if moderation is None:
            return np.broadcast_to(self.best_arms(shifts, n), (self.horizon, n)).copy()
        centre = (ARM_LOW + ARM_HIGH) / 2 + (0.0 if shifts is None else shifts[None, :, :])
        return np.argmax(centre + moderation, axis=2).astype(np.int64)

    # --- rewards -------------------------------------------------------------------------------

    def rewards(self, steps: FloatArray, adjust: FloatArray, arms: IntArray,
                shifts: FloatArray | None = None, moderation: FloatArray | None = None) -> FloatArray:
        """Eq. (7) for one day: ``S * (1 + r)``, r = low + (high - low) * U of the pulled arms;
        with ``shifts`` (n, K) (``Simulator.shifts``) each run's range moved by its arm's shift,
        with ``moderation`` (n, K) (the day's row of ``Simulator.moderation``) by the context's."""
        low = ARM_LOW[arms]
        r = low + (ARM_HIGH[arms] - low) * adjust
        if shifts is not None:
            r = r + shifts[np.arange(arms.shape[0]), arms]
        if moderation is not None:
            r = r + moderation[np.arange(arms.shape[0]), arms]
        reward = steps * (1.0 + r)
        return np.rint(reward) if self.integer else reward
