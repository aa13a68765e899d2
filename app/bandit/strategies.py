"""Strategies: how estimates become a choice.

A strategy gives, for study day t (1-based), a probability of exploring (choosing an arm
uniformly at random) and a score per arm; otherwise the arm with the highest score is chosen
(ties broken uniformly at random). Forced exploration is applied by the policy before either.

``scores_one`` is ``scores`` for one player's ``PlayerEstimate`` (the service's single-player
path): the same operations on Python floats, the same bits (tests/core/test_single_player.py).
A strategy with ``per_row_days`` also takes (n,) days, each row's own (rolling enrollment decides
players on different study days as one batch), its day-dependent terms then a column; the
others are called per group of rows sharing a day (``app.bandit.available.by_day``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import special

from app.bandit.config import EDecrConfig, EGreedyConfig, KnowledgeGradientConfig, UCB1Config, UCBTConfig
from app.bandit.oracles import Estimate, PlayerEstimate

__all__ = ["UCB1", "UCBT", "EDecr", "EGreedy", "KnowledgeGradient", "Strategy", "student_t_critical"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class EGreedy:
    """Explore with probability epsilon; else the arm with the highest estimate."""

    min_pulls = 0
    needs_stderr = False
    samples = False
    per_row_days = True

    def __init__(self, config: EGreedyConfig) -> None:
        self.config = config

    def explore_probability(self, day: int) -> float:
        return self.config.epsilon

    def scores(self, est: Estimate, day: int) -> FloatArray:
        return est.value

    def scores_one(self, est: PlayerEstimate, day: int) -> list[float]:
        return est.value


class EDecr:
    """Explore with probability 1 / t**epsilon (t the 1-based day); else the best estimate."""

    min_pulls = 0
    needs_stderr = False
    samples = False
    per_row_days = False

    def __init__(self, config: EDecrConfig) -> None:
        self.config = config

    def explore_probability(self, day: int) -> float:
        return min(1.0, 1.0 / float(day) ** self.config.epsilon)

    def scores(self, est: Estimate, day: int) -> FloatArray:
        return est.value

    def scores_one(self, est: PlayerEstimate, day: int) -> list[float]:
        return est.value


class UCB1:
    """Score ``mean_a + c * sqrt(2 ln t / n_a)``; an arm with n_a = 0 scores +inf."""

    min_pulls = 0
    needs_stderr = False
    samples = False
    per_row_days = False

    def __init__(self, config: UCB1Config) -> None:
        self.config = config

    def explore_probability(self, day: int) -> float:
        return 0.0

    def scores(self, est: Estimate, day: int) -> FloatArray:
        two_ln_t = 2.0 * math.log(day)  # scalar: identical for every batch size
        seen = est.count > 0
        bonus = self.config.c * np.sqrt(two_ln_t / np.where(seen, est.count, 1))
        return est.value + np.where(seen, bonus, np.inf)

    def scores_one(self, est: PlayerEstimate, day: int) -> list[float]:
        two_ln_t = 2.0 * math.log(day)
        c = self.config.c
        return [
            v + (c * math.sqrt(two_ln_t / n) if n > 0 else math.inf)
            for v, n in zip(est.value, est.count, strict=True)
        ]


@lru_cache(maxsize=64)
def _t_table(confidence: float, normal_beyond_df: int) -> FloatArray:
    """t*[df] for df = 0..normal_beyond_df + 1; df = 0 is +inf, the last entry the normal quantile.

    ``special.stdtrit`` and ``special.ndtri`` are the functions ``scipy.stats.t.ppf`` and
    ``scipy.stats.norm.ppf`` evaluate (the same bits, tests/core/test_algorithms.py), without
    importing ``scipy.stats``, which would cost every process start about a second of CPU."""
    df = np.arange(1, normal_beyond_df + 1)
    table = np.empty(normal_beyond_df + 2)
    table[0] = np.inf
    table[1 : normal_beyond_df + 1] = special.stdtrit(df, confidence)
    table[-1] = special.ndtri(confidence)
    table.flags.writeable = False
    return table


@lru_cache(maxsize=64)
def _t_list(confidence: float, normal_beyond_df: int) -> list[float]:
    """``_t_table`` as Python floats (the same values: the single-player path looks them up)."""
    return [float(v) for v in _t_table(confidence, normal_beyond_df)]


def student_t_critical(dof: npt.NDArray[np.int64], confidence: float = 0.99, normal_beyond_df: int = 200) -> FloatArray:
    """One-sided critical value t* of Student's t with ``dof`` degrees of freedom.

    Beyond ``normal_beyond_df`` degrees of freedom the standard normal quantile is used.
    """
    table = _t_table(confidence, normal_beyond_df)
    return table[np.clip(dof, 0, normal_beyond_df + 1)]


class UCBT:
    """Score ``mean_a + t* * s_a / sqrt(n_a)`` (the oracle's stderr); no tunable constant."""

    needs_stderr = True
    samples = False
    per_row_days = True

    def __init__(self, config: UCBTConfig) -> None:
        self.config = config
        self.min_pulls = config.min_pulls

    def explore_probability(self, day: int) -> float:
        return 0.0

    def scores(self, est: Estimate, day: int) -> FloatArray:
        assert est.stderr is not None and est.dof is not None
        crit = student_t_critical(est.dof, self.config.confidence, self.config.normal_beyond_df)
        return est.value + crit * est.stderr

    def scores_one(self, est: PlayerEstimate, day: int) -> list[float]:
        assert est.stderr is not None and est.dof is not None
        table = _t_list(self.config.confidence, self.config.normal_beyond_df)
        top = len(table) - 1
        return [
            v + table[min(max(dof, 0), top)] * se
            for v, se, dof in zip(est.value, est.stderr, est.dof, strict=True)
        ]


class KnowledgeGradient:
    """Score ``value_a + (horizon - t)+ * KG_a`` (``KnowledgeGradientConfig``): the online
    knowledge gradient (Ryzhov, Powell and Frazier 2012) with the study's known horizon.

    An arm without a finite stderr (never or once observed, unpooled) scores +inf, so it is
    tried first. Each arm's one-observation noise is the estimate's ``noise`` where it has one
    (the pooled "effects" posterior), else ``stderr * sqrt(n_a)`` (the mean oracle's sample
    standard deviation). With ``pulls`` > 1 the bonus is KG(*)'s: the best over m = 1, 2, 4, ...
    (at most ``pulls`` and the days left) of ((days left) + 1 - m) / m times the gain of m
    observations (``KnowledgeGradientConfig``).
    """

    min_pulls = 0
    needs_stderr = True
    samples = False
    per_row_days = True

    def __init__(self, config: KnowledgeGradientConfig) -> None:
        self.config = config

    def explore_probability(self, day: int | IntArray) -> float | FloatArray:
        if isinstance(day, np.ndarray):
            return np.where(day == self.config.pilot_day, 1.0, 0.0)
        return 1.0 if day == self.config.pilot_day else 0.0

    def scores(self, est: Estimate, day: int | IntArray) -> FloatArray:
        """Also for (n,) days, each row's own: its days left a column (the same operations)."""
        assert est.stderr is not None
        value, se = est.value, est.stderr
        left: Any = (np.maximum(self.config.horizon - day, 0).astype(np.float64) if isinstance(day, np.ndarray)
                     else float(max(self.config.horizon - day, 0)))
        k = value.shape[1]
        if k == 1:  # one arm (the others unavailable): nothing to learn that would change the choice
            return np.where(np.isfinite(se) & np.isfinite(value), value, np.inf)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            var = se * se
            noise2 = var * np.maximum(est.count, 1)
            if est.noise is not None:  # NaN: a row without it (unpooled in a pooled batch)
                noise2 = np.where(np.isnan(est.noise), noise2, est.noise * est.noise)
            step = var / np.sqrt(var + noise2)  # s~: sd of the change one observation makes
            out = np.empty_like(value)
            for a in range(k):
                others = [value[:, b] for b in range(k) if b != a]
                rival = others[0]
                for o in others[1:]:
                    rival = np.maximum(rival, o)
                gap = np.abs(value[:, a] - rival)
                z = -gap / step[:, a]
                gain = step[:, a] * (z * special.ndtr(z) + np.exp(-0.5 * z * z) / _SQRT_2PI)
                gain = np.where(step[:, a] > 0.0, gain, 0.0)
                bonus = left * gain
                m = 2
                while m <= self.config.pulls and m <= np.max(left):  # KG(*): m observations at once
                    step_m = var[:, a] / np.sqrt(var[:, a] + noise2[:, a] / m)
                    z = -gap / step_m
                    gain = step_m * (z * special.ndtr(z) + np.exp(-0.5 * z * z) / _SQRT_2PI)
                    more = np.maximum(bonus, np.where(step_m > 0.0, gain, 0.0) * ((left + 1.0 - m) / m))
                    bonus = np.where(m <= left, more, bonus)
                    m *= 2
                out[:, a] = value[:, a] + bonus
        return np.where(np.isfinite(se) & np.isfinite(value), out, np.inf)

    def scores_one(self, est: PlayerEstimate, day: int) -> list[float]:
        """``scores`` on a batch of one (numpy's exp and ndtr, so the batch row's bits)."""
        assert est.stderr is not None
        one = Estimate(np.array([est.value]), np.array([est.stderr]), None, np.array([est.count]),
                       noise=None if est.noise is None else np.array([est.noise]))
        return [float(x) for x in self.scores(one, day)[0]]


_SQRT_2PI = math.sqrt(2.0 * math.pi)

Strategy = EGreedy | EDecr | UCB1 | UCBT | KnowledgeGradient
