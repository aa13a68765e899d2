"""Off-policy evaluation: what a target policy would have scored at each logged decision.

The estimand (docs/evaluation.md) is a one-step counterfactual on the logged histories: at every
logged decision j (player i, study day t, history H_j = the player's arms, rewards and observed
mask of days 1..t-1) the target policy pi chooses from its own distribution pi(. | H_j, t), gets
that arm's expected reward, and the player goes back to the logged trajectory. Its value is

    V(pi) = E[ sum_j sum_a pi(a | H_j) mu_j(a) ] / E[number of decisions],

the expectation over players drawn as the logged ones were, mu_j(a) the expected reward of arm a
at decision j. It is not the value of running a learning target for a whole study: that changes
the histories too.

With w_j = pi(A_j | H_j) / p_j (A_j the logged arm, p_j its logging probability), R_j the reward
and q_j(a) the direct model (the target's own oracle estimate from H_j), over the M decisions
with a reward:

    IPS   = sum_j w_j R_j / M
    SNIPS = sum_j w_j R_j / sum_j w_j
    DR    = sum_j [ sum_a pi(a | H_j) q_j(a) + w_j (R_j - q_j(A_j)) ] / M
    DM    = sum_j sum_a pi(a | H_j) q_j(a) / M              (model only; no support needed)

Standard errors are player-clustered sandwich (delta-method) errors: a player's decisions are
dependent (they share a history), players are independent. With per-player totals, a ratio
estimate V = sum_i Y_i / sum_i D_i has variance G/(G-1) sum_i (Y_i - V D_i)^2 / (sum_i D_i)^2
over the G players (D_i the player's decisions, or for SNIPS their summed weights). Intervals
are V +- t*(G - 1) se with Student's t.

Where the target gives probability to an arm the logging policy gave probability 0 (or an
unknown, NaN, probability), IPS, SNIPS and DR are not identifiable: they are reported as None.

Batch-first like the rest of the core: logs are (n_players, T) arrays, position t of row i being
the player's study day t + 1 (the service's days have no gaps), the history of a decision the
earlier positions of its row. The target's distributions come from the core itself (the target's
``Policy`` folds the same histories, day by day, and ``decide`` gives every arm's probability;
those do not depend on the decision uniforms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.bandit.config import BanditConfig
from app.bandit.policy import Policy
from app.bandit.strategies import student_t_critical

__all__ = [
    "Evaluation",
    "Interval",
    "LoggedDecisions",
    "PlayerSums",
    "TargetView",
    "evaluate",
    "player_sums",
    "summarise",
    "target_view",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

LEVEL = 0.95


@dataclass(frozen=True)
class LoggedDecisions:
    """Logged decisions of n players, padded to T positions; shapes (n, T) unless noted.

    ``arms``: the logged arm; ``rewards`` (any value where not ``observed``); ``observed``: the
    reward is known (it is in the history of the player's later decisions, and the decision is
    evaluated); ``propensity``: the logging probability of the logged arm; ``probabilities``
    (n, T, K): the logging policy's whole distribution (NaN where unknown); ``valid``: the
    position is a decision (False for the padding after a shorter player's last day).
    """

    arms: IntArray
    rewards: FloatArray
    observed: BoolArray
    propensity: FloatArray
    probabilities: FloatArray
    valid: BoolArray | None = None

    def __post_init__(self) -> None:
        shape = self.arms.shape
        if len(shape) != 2:
            raise ValueError("arms must be (n_players, T)")
        for name in ("rewards", "observed", "propensity", "valid"):
            value = getattr(self, name)
            if value is not None and value.shape != shape:
                raise ValueError(f"{name} must have the shape of arms, {shape}")
        if self.probabilities.shape[:2] != shape or self.probabilities.ndim != 3:
            raise ValueError(f"probabilities must be (n_players, T, K) with (n_players, T) = {shape}")

    @property
    def used(self) -> BoolArray:
        """The decisions evaluated: valid ones with a reward."""
        return self.observed if self.valid is None else self.observed & self.valid


@dataclass(frozen=True)
class TargetView:
    """The target at every logged position, shapes (n, T, K): its distribution and the direct
    model (its oracle's per-arm estimate; see ``target_view`` for arms without an estimate)."""

    probabilities: FloatArray
    model: FloatArray


def target_view(config: BanditConfig, log: LoggedDecisions, fallback: FloatArray | None = None) -> TargetView:
    """The target's distribution and direct model at every position of ``log``, by the core.

    One pass over the positions for all players at once: the target's oracle state is updated
    with each day's logged arm, reward and observed flag, as the engine and the service fold a
    history. The direct model is the oracle's estimate; an arm it has no finite estimate for
    (no observation yet, an underdetermined fit without a mean) gets the mean of the player's
    observed rewards so far, and before the player has any, ``fallback`` (n,) (default: the
    mean reward over all evaluated decisions of the log).
    """
    policy = Policy(config)
    n, horizon = log.arms.shape
    k = policy.n_arms
    if log.probabilities.shape[2] != k:
        raise ValueError(f"the log has {log.probabilities.shape[2]} arms, the target {k}")
    used = log.used
    if fallback is None:
        fallback = np.full(n, float(log.rewards[used].mean()) if used.any() else 0.0)
    observed = used  # padding neither counts as history nor is evaluated
    arms = np.where(observed, log.arms, 0)  # an unobserved position's arm does not change the state
    rewards = np.where(observed, log.rewards, 0.0)
    probabilities = np.empty((n, horizon, k))
    model = np.empty((n, horizon, k))
    zeros = np.zeros(n)
    halves = np.full((n, k), 0.5)  # a sampling target's posterior draws: its arm is not used here
    state = policy.init(n)
    seen_sum, seen_n = np.zeros(n), np.zeros(n)
    for t in range(horizon):
        target = policy.decide(state, t + 1, zeros, zeros, halves).probabilities
        assert target is not None
        probabilities[:, t] = target
        value = policy.oracle.estimate(state).value
        prior = np.where(seen_n > 0, seen_sum / np.maximum(seen_n, 1), fallback)
        model[:, t] = np.where(np.isfinite(value), value, prior[:, None])
        state = policy.update(state, arms[:, t], rewards[:, t], observed[:, t])
        seen_sum += rewards[:, t]
        seen_n += observed[:, t]
    return TargetView(probabilities, model)


@dataclass(frozen=True)
class PlayerSums:
    """Per-player totals over the evaluated decisions, shapes (n,): all an evaluation needs.

    ``decisions``; ``reward``: sum R; ``weight``: sum w; ``weight_sq``: sum w^2; ``ips``: sum
    w R; ``dr``: sum of the DR terms; ``dm``: sum of the model terms; ``unsupported``: decisions
    where the target gives probability to an arm without logging support.
    """

    decisions: FloatArray
    reward: FloatArray
    weight: FloatArray
    weight_sq: FloatArray
    ips: FloatArray
    dr: FloatArray
    dm: FloatArray
    unsupported: FloatArray

    def take(self, rows: slice | IntArray) -> PlayerSums:
        return PlayerSums(**{f: getattr(self, f)[rows] for f in self.__dataclass_fields__})


def player_sums(log: LoggedDecisions, view: TargetView) -> PlayerSums:
    """Per-decision IPS, DR and DM terms of the target ``view`` on ``log``, summed per player."""
    used = log.used
    pi = view.probabilities
    arms = np.where(used, log.arms, 0)[..., None]
    pi_logged = np.take_along_axis(pi, arms, axis=2)[..., 0]
    q_logged = np.take_along_axis(view.model, arms, axis=2)[..., 0]
    propensity = np.where(used, log.propensity, 1.0)
    if (propensity[used] <= 0).any():
        raise ValueError("a logged arm has logging probability 0")
    unsupported = used & ((pi > 0) & ~(log.probabilities > 0)).any(axis=2)
    weight = np.where(used, pi_logged / propensity, 0.0)
    reward = np.where(used, log.rewards, 0.0)
    dm = np.where(used, (pi * view.model).sum(axis=2), 0.0)
    # An unsupported decision's weight is meaningless; its terms are zeroed (reported as such).
    weight = np.where(unsupported, 0.0, weight)
    dr = dm + weight * (reward - np.where(used, q_logged, 0.0))

    def total(x: npt.NDArray[np.generic]) -> FloatArray:
        return np.asarray(x, dtype=np.float64).sum(axis=1)

    return PlayerSums(
        decisions=total(used), reward=total(reward), weight=total(weight),
        weight_sq=total(weight * weight), ips=total(weight * reward), dr=total(dr), dm=total(dm),
        unsupported=total(unsupported),
    )


@dataclass(frozen=True)
class Interval:
    """An estimate, its player-clustered standard error and its 95 % interval (low, high)."""

    estimate: float
    se: float
    ci95: tuple[float, float]


@dataclass(frozen=True)
class Evaluation:
    """A target evaluated on logged decisions (see the module docstring).

    ``ips``, ``snips``, ``dr`` are None when not identifiable (``unsupported_share`` > 0) or
    there are no decisions; ``dm`` (model only) and ``logged`` (the logged mean reward) are None
    only without decisions. ``ess``: Kish's effective sample size (sum w)^2 / sum w^2.
    """

    decisions: int
    players: int
    logged: Interval | None
    ips: Interval | None
    snips: Interval | None
    dr: Interval | None
    dm: Interval | None
    ess: float
    unsupported_share: float | None

    @property
    def identifiable(self) -> bool:
        return self.ips is not None


def _ratio(num: FloatArray, den: FloatArray, crit: float) -> Interval | None:
    """sum(num) / sum(den) with its player-clustered sandwich error; None if sum(den) is 0."""
    total = math.fsum(den.tolist())
    if total <= 0:
        return None
    value = math.fsum(num.tolist()) / total
    g = num.shape[0]
    if g < 2:
        return Interval(value, math.nan, (math.nan, math.nan))
    resid = num - value * den
    se = math.sqrt(g / (g - 1) * math.fsum((resid * resid).tolist())) / total
    return Interval(value, se, (value - crit * se, value + crit * se))


def summarise(sums: PlayerSums) -> Evaluation:
    """The estimates from per-player totals (``player_sums``; any subset of players)."""
    keep = sums.decisions > 0
    s = sums.take(np.flatnonzero(keep))
    players = int(keep.sum())
    decisions = round(math.fsum(s.decisions.tolist()))
    if decisions == 0:
        return Evaluation(0, 0, None, None, None, None, None, 0.0, None)
    crit = float(student_t_critical(np.array([max(players - 1, 0)]), 0.5 + LEVEL / 2)[0])
    unsupported = math.fsum(s.unsupported.tolist()) / decisions
    w_sum, w_sq = math.fsum(s.weight.tolist()), math.fsum(s.weight_sq.tolist())
    ess = w_sum * w_sum / w_sq if w_sq > 0 else 0.0
    ok = unsupported == 0
    return Evaluation(
        decisions=decisions,
        players=players,
        logged=_ratio(s.reward, s.decisions, crit),
        ips=_ratio(s.ips, s.decisions, crit) if ok else None,
        snips=_ratio(s.ips, s.weight, crit) if ok else None,
        dr=_ratio(s.dr, s.decisions, crit) if ok else None,
        dm=_ratio(s.dm, s.decisions, crit),
        ess=ess,
        unsupported_share=unsupported,
    )


def evaluate(log: LoggedDecisions, target: BanditConfig) -> Evaluation:
    """Evaluate ``target`` on ``log``: ``summarise(player_sums(log, target_view(target, log)))``."""
    return summarise(player_sums(log, target_view(target, log)))
