"""The policy's decisions: ``Decision`` (a batch), ``PlayerDecision`` (one player) and the
names of the decision rule's branches (``REASONS``; see ``app.bandit.policy``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["REASONS", "RESTRICTED_SUFFIX", "Decision", "PlayerDecision", "reason_name"]

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


# Which branch of the decision rule chose the arm; ``Decision.reason`` holds indices into it.
REASONS: tuple[str, ...] = (
    "forced",  # the forced-exploration phase's quota draw
    "explore",  # the strategy's uniform exploration (epsilon-greedy / -decreasing)
    "exploit",  # the highest score, ties shared uniformly
    "sample",  # a draw from the strategy's own distribution (Thompson sampling)
    "floor",  # the min_propensity floor's uniform draw
    "fallback",  # the rule could not compute (a non-finite value): uniform over the available arms
)
FORCED, EXPLORE, EXPLOIT, SAMPLE, FLOOR, FALLBACK = range(len(REASONS))

# Appended to the reason's name when the decision was made among fewer than all arms.
RESTRICTED_SUFFIX = ":avail"


def reason_name(reason: int, restricted: bool = False) -> str:
    """The logged name of a ``Decision.reason`` index; ``restricted``: the row's available arms
    were fewer than all (``"exploit:avail"``)."""
    return REASONS[reason] + RESTRICTED_SUFFIX if restricted else REASONS[reason]


@dataclass(frozen=True)
class Decision:
    """A batch of decisions. Shapes (n,): the chosen arm, its propensity (== its entry of
    ``probabilities``, the same float), whether the forced-exploration phase was on, and the
    ``reason`` (int8 index into ``REASONS``); ``probabilities`` (n, K): every arm's probability
    under the policy at that decision, the floor applied. ``propensity`` and ``probabilities``
    are None when ``decide`` was asked not to compute them."""

    arms: IntArray
    propensity: FloatArray | None
    forced: BoolArray
    probabilities: FloatArray | None
    reason: npt.NDArray[np.int8]


@dataclass(frozen=True)
class PlayerDecision:
    """One player's ``Decision``: the chosen arm, its propensity, whether the forced phase was
    on, every arm's probability and the reason's name (an entry of ``REASONS``)."""

    arm: int
    propensity: float
    forced: bool
    probabilities: tuple[float, ...]
    reason: str
