"""The day's context in simulation: a weekday/weekend indicator, a weather value and rain.

A ``Simulator`` with a ``ContextModel`` (``Simulator.context``) is the paper's simulator whose base
steps and arm adjustment ranges move with the day's context (docs/context.md, "Simulated
context"). Per run i and study day t (every parameter a field of ``ContextModel``):

- ``weekend`` (binary): run i starts on a weekday s_i drawn uniformly from 0..6 (0 = Monday);
  day t is a weekend day when (s_i + t - 1) mod 7 is 5 or 6.
- ``weather`` (numeric, a standardized temperature-like value): a per-run AR(1) w_t = phi w_{t-1}
  + sqrt(1 - phi^2) e_t, e ~ N(0, 1), started stationary (w_1 = e_1), so w_t ~ N(0, 1) every day;
  the value reported (and used) is w_t clipped to [-3, 3] (the recursion runs on the unclipped
  values). phi = 0.7: warm and cold spells of a few days.
- ``rain`` (binary): i.i.d. with probability 0.3 per day.

Base steps: S' = S (1 + a_weekend weekend + a_weather weather + a_rain rain), clipped at 0 (never
binding at the defaults: the factor is at least 1 - 0.10 - 0.15 - 0.15 = 0.6). The pattern
simulator's AR(7) process runs on the paper's S, and the factor scales the day's level only.

Arm moderation: arm a's adjustment range moves by kappa_i (weekend m_a + weather v_a), with
m = (0, +0.15, 0) (on weekends the middle arm B gains, so that for kappa_i > 2/3 it is the best
arm on weekend days: only indicator arm effects can choose it, value effects are monotone in O_a)
and v = (+0.06, 0, -0.06) per unit of weather (on warm days A gains on C: A beats C when
kappa_i w_t > 1.67, C beats B on weekdays unless kappa_i w_t > 1.67). kappa_i ~ U(0, 2) (mean 1)
per player: for players with a small kappa the best arm is C whatever the context, for the
others it differs by context. The heterogeneity shifts d_ia (``Simulator.shifts``) add unchanged.

Rain shifts the level only: a feature that matters for the reward but not for the choice of arm.

Randomness: block b's context draws come from ``SeedSequence([seed, code, b, CONTEXT_STREAM])``
(in this order: start weekdays, kappa, the weather's normals, the rain uniforms), a stream of its
own, so the base steps' and adjustments' draws and the heterogeneity shifts are the paper's.

The engine and the replay encode the context as the service does: ``features`` gives the dict
next-arm takes (``{"weekend": bool, "weather": float, "rain": bool}``), ``encode_days`` the
oracle's columns for a whole chunk, equal to ``app.bandit.context.encode`` of those dicts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit.config import ContextFeature

__all__ = ["CONTEXT_FEATURES", "CONTEXT_STREAM", "ContextModel", "DayContexts", "encode_days", "features"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

CONTEXT_STREAM = 2  # the context's entry of a block's SeedSequence (SHIFT_STREAM is 1)
WEEKEND_DAYS = (5, 6)

# The features a contextual experiment declares for these simulators: every value is always sent,
# so the missing default is never used (and no missing-indicator column is added).
CONTEXT_FEATURES = (
    ContextFeature(name="weekend", kind="binary", missing=False),
    ContextFeature(name="weather", kind="numeric", low=-3.0, high=3.0, missing=0.0),
    ContextFeature(name="rain", kind="binary", missing=False),
)


@dataclass(frozen=True)
class ContextModel:
    """The context's parameters (see the module docstring); the defaults are the documented ones."""

    weekend_steps: float = -0.10  # a_weekend: fewer steps on weekend days
    weather_steps: float = 0.05  # a_weather: per unit of standardized weather (warmer: more)
    rain_steps: float = -0.15  # a_rain: fewer steps on rainy days
    rain_rate: float = 0.3
    weather_ar: float = 0.7  # phi
    weather_clip: float = 3.0
    weekend_moderation: tuple[float, ...] = (0.0, 0.15, 0.0)  # m_a
    weather_moderation: tuple[float, ...] = (0.06, 0.0, -0.06)  # v_a
    kappa_high: float = 2.0  # kappa_i ~ U(0, kappa_high)

    def __post_init__(self) -> None:
        if not 0.0 <= self.rain_rate <= 1.0 or not -1.0 < self.weather_ar < 1.0:
            raise ValueError("rain_rate must lie in [0, 1] and weather_ar in (-1, 1)")
        if len(self.weekend_moderation) != len(self.weather_moderation) or self.kappa_high < 0:
            raise ValueError("one moderation per arm in both, and kappa_high >= 0")

    def block(self, rng: np.random.Generator, horizon: int, n: int) -> DayContexts:
        """One block's draws (see the module's randomness order), shapes (h, n) and (n,)."""
        start = rng.integers(0, 7, n)
        kappa = rng.uniform(0.0, self.kappa_high, n)
        e = rng.standard_normal((horizon, n))
        rain = rng.random((horizon, n)) < self.rain_rate
        w = np.empty((horizon, n))
        w[0] = e[0]
        phi, rho = self.weather_ar, math.sqrt(1.0 - self.weather_ar**2)
        for t in range(1, horizon):
            w[t] = phi * w[t - 1] + rho * e[t]
        weekend = np.isin((start[None, :] + np.arange(horizon)[:, None]) % 7, WEEKEND_DAYS)
        return DayContexts(weekend, np.clip(w, -self.weather_clip, self.weather_clip), rain, kappa)

    def step_factor(self, ctx: DayContexts) -> FloatArray:
        """The base steps' factor (h, n): 1 + a_weekend weekend + a_weather weather + a_rain rain, >= 0."""
        f = 1.0 + self.weekend_steps * ctx.weekend + self.weather_steps * ctx.weather + self.rain_steps * ctx.rain
        return np.maximum(f, 0.0)

    def moderation(self, ctx: DayContexts) -> FloatArray:
        """Each arm's range shift (h, n, K): kappa_i (weekend m_a + weather v_a)."""
        m = np.asarray(self.weekend_moderation)
        v = np.asarray(self.weather_moderation)
        return ctx.kappa[None, :, None] * (ctx.weekend[:, :, None] * m + ctx.weather[:, :, None] * v)


@dataclass(frozen=True)
class DayContexts:
    """Raw context values of some runs: weekend, weather, rain (h, n) and each run's kappa (n,)."""

    weekend: BoolArray
    weather: FloatArray
    rain: BoolArray
    kappa: FloatArray

    def columns(self, names: Sequence[str]) -> dict[str, npt.NDArray[Any]]:
        table = {"weekend": self.weekend, "weather": self.weather, "rain": self.rain}
        return {n: table[n] for n in names}


def features(ctx: DayContexts, day: int, run: int, names: Sequence[str] | None = None) -> dict[str, Any]:
    """The context dict next-arm takes for study day ``day`` (1-based) of column ``run``
    (``names``: the experiment's features, default all three)."""
    names = [f.name for f in CONTEXT_FEATURES] if names is None else names
    return {k: (bool(v[day - 1, run]) if v.dtype == np.bool_ else float(v[day - 1, run]))
            for k, v in ctx.columns(names).items()}


def encode_days(declared: Sequence[ContextFeature], ctx: DayContexts) -> FloatArray:
    """The encoded context columns (h, n, c) of every day and run for the declared features:
    ``app.bandit.context.encode(declared, features(ctx, t, i))`` for every (t, i), vectorised
    (every value present, so a missing indicator is 0). Raises for a feature the context lacks."""
    h, n = ctx.weekend.shape
    raw = ctx.columns([f.name for f in declared]) if all(
        f.name in ("weekend", "weather", "rain") for f in declared) else None
    if raw is None:
        unknown = [f.name for f in declared if f.name not in ("weekend", "weather", "rain")]
        raise ValueError(f"the simulated context has no feature {unknown[0]!r} (weekend, weather, rain)")
    cols: list[FloatArray] = []
    for f in declared:
        v = raw[f.name]
        if f.kind == "numeric":
            if v.dtype == np.bool_:
                raise ValueError(f"feature {f.name!r} is binary in the simulated context, declared numeric")
            assert f.low is not None and f.high is not None
            if (v < f.low).any() or (v > f.high).any():
                raise ValueError(f"feature {f.name!r}: simulated values outside [{f.low:g}, {f.high:g}]")
            cols.append(v.astype(np.float64))
        elif f.kind == "binary":
            if v.dtype != np.bool_:
                raise ValueError(f"feature {f.name!r} is numeric in the simulated context, declared binary")
            cols.append(v.astype(np.float64))
        else:
            raise ValueError(f"feature {f.name!r}: the simulated context has no categorical feature")
        if isinstance(f.missing, str) and f.missing == "indicator":
            cols.append(np.zeros((h, n)))
    return np.stack(cols, axis=2) if cols else np.zeros((h, n, 0))
