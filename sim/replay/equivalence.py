"""Decision-by-decision comparison of a replay with the in-process engine.

The engine (``sim.engine.trajectories``) plays the same cell for the same run ids and seed; run i
is the player named ``str(i)``, so both draw the same decision uniforms and see the same simulator
streams. Without faults they must agree on every arm, propensity and reward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.engine import trajectories
from sim.replay.runner import CellReplay, cell_label

__all__ = ["Equivalence", "compare_with_engine"]

_MAX_DETAILS = 10


@dataclass
class Equivalence:
    """Counts over the compared decisions; ``mismatches`` counts differing arms."""

    decisions: int = 0
    mismatches: int = 0
    propensity_mismatches: int = 0
    reward_mismatches: int = 0
    details: list[str] = field(default_factory=list)

    def add(self, other: Equivalence) -> None:
        self.decisions += other.decisions
        self.mismatches += other.mismatches
        self.propensity_mismatches += other.propensity_mismatches
        self.reward_mismatches += other.reward_mismatches
        self.details += other.details[: max(0, _MAX_DETAILS - len(self.details))]

    @property
    def ok(self) -> bool:
        return not (self.mismatches or self.propensity_mismatches or self.reward_mismatches)

    def as_dict(self) -> dict[str, object]:
        return {
            "decisions": self.decisions,
            "mismatches": self.mismatches,
            "propensity_mismatches": self.propensity_mismatches,
            "reward_mismatches": self.reward_mismatches,
        }


def compare_with_engine(result: CellReplay) -> Equivalence:
    """Compare a fault-free replay with the engine's trajectories of the same runs."""
    h, n = result.horizon, len(result.run_ids)
    if any(len(log) != h or any(not d.sent for d in log) for log in result.logs):
        raise ValueError("the engine comparison needs a fault-free replay (every day decided and rewarded)")
    engine = trajectories(result.cell, result.seed, result.run_ids)  # shapes (n, h)
    arms = result.arms_by_day().T
    propensity = np.array([[d.propensity for d in log] for log in result.logs]).reshape(n, h)
    rewards = np.array([[float(d.steps) for d in log] for log in result.logs]).reshape(n, h)  # type: ignore[arg-type]
    eq = Equivalence(decisions=h * n)
    arm_diff = arms != engine.arms
    # The service stores the propensity as a float64 and sends it as JSON (shortest round-trip
    # repr), so it must come back bit for bit.
    p_diff = propensity != engine.propensity
    r_diff = rewards != engine.rewards
    eq.mismatches = int(arm_diff.sum())
    eq.propensity_mismatches = int(p_diff.sum())
    eq.reward_mismatches = int(r_diff.sum())
    for j, t in zip(*np.nonzero(arm_diff | p_diff | r_diff), strict=True):
        if len(eq.details) >= _MAX_DETAILS:
            break
        eq.details.append(
            f"{cell_label(result.cell)} player {result.run_ids[j]} day {t + 1}: service arm {arms[j, t]} "
            f"p={propensity[j, t]!r} steps={rewards[j, t]:g}; engine arm {engine.arms[j, t]} "
            f"p={engine.propensity[j, t]!r} steps={engine.rewards[j, t]:g}"
        )
    return eq
