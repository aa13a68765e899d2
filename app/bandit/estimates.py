"""What oracles give and hold: the per-arm ``Estimate`` (batch) and ``PlayerEstimate`` (one
player), the ``State`` / ``PlayerState`` containers, numpy's ``maximum`` on floats, and the
per-row sum and inverse-CDF pick over the arm axis that the policy and Thompson sampling share."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["Estimate", "PlayerEstimate", "PlayerState", "State", "columns", "columns_one"]

State = dict[str, npt.NDArray[Any]]
# One player's state (the single-player path): the keys of State, values as Python ints, floats
# and lists of them (per arm, per packed X'X entry, per lag).
PlayerState = dict[str, Any]
FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Estimate:
    """Per-arm estimates, each of shape (n, K).

    ``value``: expected reward (+inf for an arm with no usable observation, so that any
    strategy tries it first). ``stderr``: standard error of ``value`` (+inf where undefined),
    or None when not asked for. ``dof``: degrees of freedom behind ``stderr``.
    ``count``: observed pulls per arm.

    The regression oracle, asked for stderr, also gives the posterior of the coefficient of
    O_a, the only feature in which the arms differ, shape (n,): ``effect`` (reward per unit O),
    ``effect_stderr`` and ``effect_dof`` (0 where the fit is not used or has no residual
    degrees of freedom); None from the mean oracle.

    ``noise``: the standard deviation of one observation of each arm, (n, K), where the
    estimate knows it (the pooled posterior of the "effects" model); else None.

    ``arm_cov`` (n, K, K): with indicator arm effects (the contextual regression oracle, asked
    for stderr), the scale matrix of the arms' joint multivariate-t posterior relative to arm 1,
    C_ab = scale matrix entry of (Y_a - Y_1, Y_b - Y_1) (row and column of arm 1 zero), its
    location ``value`` and its degrees of freedom ``effect_dof`` (0 where the fit is not used:
    then C is 0 and ``effect`` / ``effect_stderr`` are None); see ``app.bandit.cubature``.
    """

    value: FloatArray
    stderr: FloatArray | None
    dof: IntArray | None
    count: IntArray
    effect: FloatArray | None = None
    effect_stderr: FloatArray | None = None
    effect_dof: IntArray | None = None
    noise: FloatArray | None = None
    arm_cov: FloatArray | None = None


@dataclass(frozen=True)
class PlayerEstimate:
    """One player's ``Estimate``, its row of the batch path's arrays bit for bit, as lists of
    length K: ``value`` and ``stderr`` floats, ``dof`` and ``count`` ints; the ``effect``
    fields as a float, float and int; ``arm_cov`` K lists of K floats."""

    value: list[float]
    stderr: list[float] | None
    dof: list[int] | None
    count: list[int]
    effect: float | None = None
    effect_stderr: float | None = None
    effect_dof: int | None = None
    noise: list[float] | None = None
    arm_cov: list[list[float]] | None = None


def _maximum(a: float, b: float) -> float:
    """``np.maximum`` of two floats: NaN if either is NaN, else a if a > b, else b (so -0.0 and
    0.0 give b, as numpy does; Python's ``max`` would give a)."""
    if a != a or a > b:
        return a
    return b


def _row_sum(x: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Sum over the (short) arm axis, column by column: far faster than an axis reduction."""
    total = x[:, 0]
    for a in range(1, x.shape[1]):
        total = total + x[:, a]
    return total


def _pick(weights: FloatArray, total: FloatArray, u: FloatArray) -> IntArray:
    """Index i with probability weights[i] / total per row (total = row sum), by inverse CDF of u."""
    target = u * total
    cum = weights[:, 0]
    idx = (cum <= target).astype(np.int64)
    for a in range(1, weights.shape[1] - 1):
        cum = cum + weights[:, a]
        idx += cum <= target
    return idx


def _sum_one(x: list[float]) -> float:
    """``_row_sum`` of one row: the same left-to-right additions."""
    total = x[0]
    for v in x[1:]:
        total = total + v
    return total


def _pick_one(weights: list[float], total: float, u: float) -> int:
    """``_pick`` for one row: the same cumulative sums and comparisons."""
    target = u * total
    cum = weights[0]
    idx = int(cum <= target)
    for a in range(1, len(weights) - 1):
        cum = cum + weights[a]
        idx += cum <= target
    return idx


def columns(est: Estimate, rows: IntArray, cols: IntArray) -> Estimate:
    """The estimate of ``rows`` on the arms ``cols`` (the per-row effect fields by row only)."""
    def per_arm(x: npt.NDArray[Any] | None) -> Any:
        return None if x is None else x[rows][:, cols]

    def per_row(x: npt.NDArray[Any] | None) -> Any:
        return None if x is None else x[rows]

    cov = None if est.arm_cov is None else est.arm_cov[rows][:, cols][:, :, cols]
    return Estimate(per_arm(est.value), per_arm(est.stderr), per_arm(est.dof), per_arm(est.count),
                    per_row(est.effect), per_row(est.effect_stderr), per_row(est.effect_dof), per_arm(est.noise),
                    cov)


def columns_one(est: PlayerEstimate, cols: list[int]) -> PlayerEstimate:
    """``columns`` for one player."""
    def pick(x: list[Any] | None) -> Any:
        return None if x is None else [x[c] for c in cols]

    cov = None if est.arm_cov is None else [[est.arm_cov[r][c] for c in cols] for r in cols]
    return PlayerEstimate(pick(est.value), pick(est.stderr), pick(est.dof), pick(est.count),
                          est.effect, est.effect_stderr, est.effect_dof, pick(est.noise), cov)
