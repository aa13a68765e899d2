"""Decision-by-decision comparison of a replay with the in-process engine.

The engine (``sim.engine.trajectories``) plays the same cell for the same run ids and seed; run i
is the player named ``str(i)``, so both draw the same decision uniforms and see the same simulator
streams. A pooling cell is compared with the engine's cohort mode (its players one cohort, the
prior refreshed after every day, as the replay asks the service to). Without faults they must agree on every arm, propensity, distribution over the arms
(``probabilities``, every entry bit for bit), reason and reward.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.bandit import REASONS
from sim.engine import trajectories
from sim.replay.runner import CellReplay, cell_label

__all__ = ["Equivalence", "compare_with_engine"]

_MAX_DETAILS = 10


@dataclass
class Equivalence:
    """Counts over the compared decisions; ``mismatches`` counts differing arms,
    ``probability_mismatches`` decisions whose distribution differs in any entry (or is missing)."""

    decisions: int = 0
    mismatches: int = 0
    propensity_mismatches: int = 0
    probability_mismatches: int = 0
    reason_mismatches: int = 0
    reward_mismatches: int = 0
    details: list[str] = field(default_factory=list)

    _COUNTS = (
        "mismatches", "propensity_mismatches", "probability_mismatches", "reason_mismatches", "reward_mismatches",
    )

    def add(self, other: Equivalence) -> None:
        self.decisions += other.decisions
        for name in self._COUNTS:
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.details += other.details[: max(0, _MAX_DETAILS - len(self.details))]

    @property
    def ok(self) -> bool:
        return not any(getattr(self, name) for name in self._COUNTS)

    def as_dict(self) -> dict[str, object]:
        return {"decisions": self.decisions, **{name: getattr(self, name) for name in self._COUNTS}}


def compare_with_engine(result: CellReplay) -> Equivalence:
    """Compare a fault-free replay with the engine's trajectories of the same runs."""
    h, n = result.horizon, len(result.run_ids)
    if any(len(log) != h or any(not d.sent for d in log) for log in result.logs):
        raise ValueError("the engine comparison needs a fault-free replay (every day decided and rewarded)")
    # A pooling cell's players are one cohort whose prior the service refreshed at every day's end:
    # the engine's cohort mode with a daily refresh.
    cohort: dict[str, int] = ({"cohort": n, "refresh_days": 1, "enroll_days": result.enroll_days}
                              if result.pooled else {})
    engine = trajectories(result.cell, result.seed, result.run_ids, **cohort)  # shapes (n, h), (n, h, K)
    k = result.cell.config.n_arms
    arms = result.arms_by_day().T
    propensity = np.array([[d.propensity for d in log] for log in result.logs]).reshape(n, h)
    rewards = np.array([[float(d.steps) for d in log] for log in result.logs]).reshape(n, h)  # type: ignore[arg-type]
    # NaN where the service sent no distribution (or one of another length): never equal.
    probabilities = np.array(
        [[d.probabilities if d.probabilities is not None and len(d.probabilities) == k else (np.nan,) * k
          for d in log] for log in result.logs]
    ).reshape(n, h, k)
    reasons = np.array([[d.reason for d in log] for log in result.logs], dtype=object).reshape(n, h)
    engine_reasons = np.array(REASONS, dtype=object)[engine.reason]
    if result.cell.field is not None:  # "plan" for planned decisions, the restricted names
        from sim.replay.field import engine_reasons as field_reasons

        engine_reasons = field_reasons(result, engine.reason, engine.planned, engine.available)
    eq = Equivalence(decisions=h * n)
    arm_diff = arms != engine.arms
    # The service stores the propensity as a float64 and the distribution as JSON text, and sends
    # both as JSON (shortest round-trip repr), so they must come back bit for bit.
    p_diff = propensity != engine.propensity
    dist_diff = (probabilities != engine.probabilities).any(axis=2)
    reason_diff = reasons != engine_reasons
    r_diff = rewards != engine.rewards
    eq.mismatches = int(arm_diff.sum())
    eq.propensity_mismatches = int(p_diff.sum())
    eq.probability_mismatches = int(dist_diff.sum())
    eq.reason_mismatches = int(reason_diff.sum())
    eq.reward_mismatches = int(r_diff.sum())
    for j, t in zip(*np.nonzero(arm_diff | p_diff | dist_diff | reason_diff | r_diff), strict=True):
        if len(eq.details) >= _MAX_DETAILS:
            break
        eq.details.append(
            f"{cell_label(result.cell)} player {result.run_ids[j]} day {t + 1}: service arm {arms[j, t]} "
            f"p={propensity[j, t]!r} probabilities={probabilities[j, t].tolist()!r} reason={reasons[j, t]} "
            f"steps={rewards[j, t]:g}; engine arm {engine.arms[j, t]} p={engine.propensity[j, t]!r} "
            f"probabilities={engine.probabilities[j, t].tolist()!r} reason={engine_reasons[j, t]} "
            f"steps={engine.rewards[j, t]:g}"
        )
    return eq
