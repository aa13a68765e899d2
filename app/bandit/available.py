"""Unavailable arms and the fallback: the decision among a subset of the arms.

A row whose available arms are fewer than all K is decided by the policy's rule on the
sub-problem of its m available arms: their estimates, forced-phase counts, O values and posterior
uniforms, with the floor ``min(f, 1 / m)`` among them (a validated config has f <= 1 / K <= 1 / m,
so the floor is lowered only for a config that allows more). The chosen index and the
distribution are mapped back to the K arms; an unavailable arm has probability 0. With m = K the
sub-problem is the problem itself: the policy then takes its own path, bit for bit.

The fallback, where the rule cannot compute (``unusable``: the oracle's estimate has a NaN or
-inf value, a NaN standard error or effect, e.g. an overflowing fit; or the distribution is not
finite; a row in the forced phase uses no estimate): a uniform arm among the available ones, drawn with ``u_pick`` as the floor's uniform arm is, each with probability 1 / m
(the uniform distribution floored is itself).

Rows on different study days (``by_day``: players who started on different days, decided as one
batch) are decided by the rule per group of rows sharing a day, on their rows of the estimate
computed once for the batch; each row's bits are those of a batch of its day alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit.config import BanditConfig
from app.bandit.estimates import (
    BoolArray,
    Estimate,
    FloatArray,
    IntArray,
    PlayerEstimate,
    _pick,
    _row_sum,
    columns,
)

__all__ = ["fallback", "restricted", "unusable", "unusable_one"]

RuleResult = tuple[IntArray, FloatArray | None, BoolArray, npt.NDArray[np.int8]]
Rule = Callable[..., RuleResult]


def unusable(est: Estimate) -> BoolArray:
    """Rows (n,) whose estimate the rule cannot use: a NaN or -inf value (+inf is an arm without
    observations, by design), a NaN standard error, effect, effect standard error or arm scale matrix entry."""
    value = est.value
    bad = np.isnan(value) | (value == -np.inf)
    if est.stderr is not None:
        bad = bad | np.isnan(est.stderr)
    out: BoolArray = bad.any(axis=1)
    if est.effect is not None and est.effect_stderr is not None:
        out = out | np.isnan(est.effect) | np.isnan(est.effect_stderr)
    if est.arm_cov is not None:
        out = out | np.isnan(est.arm_cov).any(axis=(1, 2))
    return out


def unusable_one(est: PlayerEstimate) -> bool:
    """``unusable`` for one player's estimate."""
    if any(v != v or v == -math.inf for v in est.value):
        return True
    if est.stderr is not None and any(s != s for s in est.stderr):
        return True
    if est.arm_cov is not None and any(c != c for row in est.arm_cov for c in row):
        return True
    return est.effect is not None and est.effect_stderr is not None and (
        est.effect != est.effect or est.effect_stderr != est.effect_stderr)


def fallback(u_pick: FloatArray, available: BoolArray) -> tuple[IntArray, FloatArray]:
    """The fallback decision where the rule cannot compute: a uniform arm among each row's
    available arms (``available`` (n, K)), drawn with ``u_pick`` as the floor's uniform arm;
    its distribution 1/m on the m available arms (the uniform distribution, floored, is
    itself). Returns (arms, probabilities)."""
    weights = available.astype(np.float64)
    total = _row_sum(weights)
    return _pick(weights, total, u_pick), weights / total[:, None]


def restricted(
    rule: Rule, config: BanditConfig, est: Estimate, count: IntArray, pulls: Any, day: int | IntArray,
    u_coin: FloatArray, u_pick: FloatArray, u_draw: FloatArray | None, available: BoolArray,
    with_probabilities: bool,
) -> RuleResult:
    """``rule`` (the policy's ``_rule``) per group of rows with the same available arms, on
    those arms' columns (see the module); (arms, probabilities or None, forced, reason) over
    the K arms."""
    n, k = available.shape
    if not available.any(axis=1).all():
        raise ValueError("every row needs at least one available arm")
    arms = np.zeros(n, dtype=np.int64)
    probabilities = np.zeros((n, k)) if with_probabilities else None
    forced = np.zeros(n, dtype=bool)
    reason = np.zeros(n, dtype=np.int8)
    patterns, group = np.unique(available, axis=0, return_inverse=True)
    group = group.reshape(-1)
    per_row = isinstance(pulls, np.ndarray) and pulls.shape[0] == n
    for g, pattern in enumerate(patterns):
        rows = np.flatnonzero(group == g)
        cols = np.flatnonzero(pattern)
        sub = columns(est, rows, cols)
        sub_pulls = pulls[rows] if per_row else pulls
        sub_draw = None if u_draw is None else u_draw[rows][:, cols]
        values = tuple(config.arm_values[c] for c in cols)
        floor = min(config.min_propensity, 1.0 / cols.size)
        a, p, f, r = rule(sub, count[rows][:, cols], sub_pulls, day[rows] if isinstance(day, np.ndarray) else day,
                          u_coin[rows], u_pick[rows], sub_draw,
                          values, floor, with_probabilities)
        arms[rows] = cols[a]
        if probabilities is not None:
            assert p is not None
            probabilities[rows[:, None], cols[None, :]] = p
        forced[rows], reason[rows] = f, r
    return arms, probabilities, forced, reason


def by_day(
    rule: Rule, config: BanditConfig, est: Estimate, count: IntArray, pulls: Any, day: int | IntArray,
    u_coin: FloatArray, u_pick: FloatArray, u_draw: FloatArray | None, available: BoolArray | None,
    with_probabilities: bool, per_row_days: bool = False,
) -> RuleResult:
    """``rule`` over all arms (``available`` None) or ``restricted`` to the available ones, for one
    study day ``day`` or for (n,) days: in one call where the strategy takes per-row days
    (``per_row_days``: its day-dependent terms a column, the same operations), else per group of
    rows with the same day, scattered back."""
    if not isinstance(day, np.ndarray) or per_row_days:
        if available is None:
            return rule(est, count, pulls, day, u_coin, u_pick, u_draw, config.arm_values, config.min_propensity,
                        with_probabilities)
        return restricted(rule, config, est, count, pulls, day, u_coin, u_pick, u_draw, available,
                          with_probabilities)
    n, k = est.value.shape
    arms = np.zeros(n, dtype=np.int64)
    probabilities = np.zeros((n, k)) if with_probabilities else None
    forced = np.zeros(n, dtype=bool)
    reason = np.zeros(n, dtype=np.int8)
    per_row = isinstance(pulls, np.ndarray) and pulls.shape[0] == n
    every = np.arange(k)
    for d in np.unique(day):
        rows = np.flatnonzero(day == d)
        a, p, f, r = by_day(rule, config, columns(est, rows, every), count[rows], pulls[rows] if per_row else pulls,
                            int(d), u_coin[rows], u_pick[rows], None if u_draw is None else u_draw[rows],
                            None if available is None else available[rows], with_probabilities)
        arms[rows], forced[rows], reason[rows] = a, f, r
        if probabilities is not None:
            assert p is not None
            probabilities[rows] = p
    return arms, probabilities, forced, reason
