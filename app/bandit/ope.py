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
and q_j(a) the direct model (the target's own oracle estimate from H_j, made bounded: see
``target_view``), over the M decisions with a reward:

    IPS   = sum_j w_j R_j / M
    SNIPS = sum_j w_j R_j / sum_j w_j
    DR    = sum_j [ w_j R_j + b_1 C_j + b_2 (1 - w_j) ] / M
          = sum_j [ sum_a pi(a | H_j) q'_j(a) + w_j (R_j - q'_j(A_j)) ] / M,  q' = b_1 q + b_2
    DM    = sum_j sum_a pi(a | H_j) q_j(a) / M              (model only; no support needed)

with the model term C_j = sum_a pi(a | H_j) q_j(a) - w_j q_j(A_j). Given H_j, C_j and 1 - w_j have
mean zero under the logging policy (its probabilities are known and q_j depends on H_j only), so
DR is IPS plus two control variates: the doubly robust estimator with the recalibrated model
b_1 q + b_2. The coefficients b minimise the player-clustered variance of the estimate (b = 0 is
IPS, b = (1, 0) the textbook DR, b = (0, V) about SNIPS; cf. Farajtabar et al. 2018, "More Robust
Doubly Robust Off-policy Evaluation"), estimated by cross-fitting: players are split into
``CONTROL_FOLDS`` groups, and each group's coefficients come from the other groups only
(``control_coefficients``), so that they are independent of the terms they multiply and DR stays
unbiased for any model. ``summarise(sums, dr="classic")`` gives the textbook DR (b = (1, 0)).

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

from app.bandit.config import BanditConfig, MeanOracleConfig
from app.bandit.mean import MeanOracle
from app.bandit.policy import Policy
from app.bandit.regression import RegressionOracle
from app.bandit.strategies import student_t_critical

__all__ = [
    "Evaluation",
    "Interval",
    "LoggedDecisions",
    "PlayerSums",
    "TargetView",
    "control_coefficients",
    "dr_controls",
    "evaluate",
    "player_sums",
    "summarise",
    "target_view",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

LEVEL = 0.95
ROWS_PER_COEF = 3.0
CONTROL_FOLDS = 5


@dataclass(frozen=True)
class LoggedDecisions:
    """Logged decisions of n players, padded to T positions; shapes (n, T) unless noted.

    ``arms``: the logged arm; ``rewards`` (any value where not ``observed``); ``observed``: the
    reward is known (it is in the history of the player's later decisions, and the decision is
    evaluated); ``propensity``: the logging probability of the logged arm; ``probabilities``
    (n, T, K): the logging policy's whole distribution (NaN where unknown); ``valid``: the
    position is a decision (False for the padding after a shorter player's last day);
    ``available`` (n, T, K): the arms the logged decision was made among (None: every arm), on
    which each target's distribution is computed as well.
    """

    arms: IntArray
    rewards: FloatArray
    observed: BoolArray
    propensity: FloatArray
    probabilities: FloatArray
    valid: BoolArray | None = None
    available: BoolArray | None = None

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
        if self.available is not None and self.available.shape != self.probabilities.shape:
            raise ValueError("available must have the shape of probabilities")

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


def target_view(
    config: BanditConfig, log: LoggedDecisions, fallback: FloatArray | None = None, *,
    clip: bool = True, rows_per_coef: float = ROWS_PER_COEF, context: FloatArray | None = None,
) -> TargetView:
    """The target's distribution and direct model at every position of ``log``, by the core.

    ``context`` (n, T, c): each position's context encoded under the *target's* features
    (``Policy.encode_context``; padding positions any value), for a target whose oracle has
    context features: its distribution and model at a decision are computed in that decision's
    context, and each earlier observation is folded with its own, as the live policy does. A
    target without features ignores it (None is then fine).

    One pass over the positions for all players at once: the target's oracle state is updated
    with each day's logged arm, reward and observed flag, as the engine and the service fold a
    history. The direct model is the target's oracle estimate from the history, made unable to
    explode:

    - a regression oracle's fit is used only once it has at least ``rows_per_coef`` times as many
      rows as coefficients; before, the per-arm means of the same history (the mean oracle);
    - an arm without a finite estimate (no observation yet) gets the mean of the player's
      observed rewards so far, and before the player has any, ``fallback`` (n,) (default: the
      mean reward over all evaluated decisions of the log);
    - with ``clip``, the value is clipped to the range [min, max] of the player's observed
      rewards so far (a per-arm or player mean is always inside it; only a regression's
      extrapolation is changed).

    Each step uses the history before the decision only, so the model term of DR keeps mean
    zero under the logging policy.
    """
    policy = Policy(config)
    n, horizon = log.arms.shape
    k = policy.n_arms
    if log.probabilities.shape[2] != k:
        raise ValueError(f"the log has {log.probabilities.shape[2]} arms, the target {k}")
    if policy.context_columns and context is None:
        raise ValueError("this target has context features: pass each logged decision's context")
    if context is not None and context.shape != (n, horizon, policy.context_columns):
        raise ValueError(f"context must be (n_players, T, {policy.context_columns}), not {context.shape}")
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
    oracle = policy.oracle
    min_rows = rows_per_coef * oracle.n_coef if isinstance(oracle, RegressionOracle) else 0.0
    means = MeanOracle(MeanOracleConfig(), config.arm_values) if min_rows > 0 else None
    seen_sum, seen_n = np.zeros(n), np.zeros(n)
    low, high = np.full(n, np.inf), np.full(n, -np.inf)
    for t in range(horizon):
        mask = None if log.available is None else log.available[:, t]
        if mask is not None:  # padding positions have no available set: every arm
            mask = mask | ~mask.any(axis=1, keepdims=True)
        today = None if context is None or not policy.contextual else context[:, t]
        target = policy.decide(state, t + 1, zeros, zeros, halves, available=mask, context=today).probabilities
        assert target is not None
        probabilities[:, t] = target
        value = (oracle.estimate(state, False, today) if policy.contextual  # type: ignore[call-arg]
                 else oracle.estimate(state)).value
        if means is not None:
            thin = state["rows"] < min_rows
            if thin.any():
                value = np.where(thin[:, None], means.estimate(state).value, value)
        prior = np.where(seen_n > 0, seen_sum / np.maximum(seen_n, 1), fallback)
        q = np.where(np.isfinite(value), value, prior[:, None])
        if clip:
            q = np.where((seen_n > 0)[:, None], np.clip(q, low[:, None], high[:, None]), q)
        model[:, t] = q
        state = policy.update(state, arms[:, t], rewards[:, t], observed[:, t], today)
        seen_sum += rewards[:, t]
        seen_n += observed[:, t]
        low = np.where(observed[:, t], np.minimum(low, rewards[:, t]), low)
        high = np.where(observed[:, t], np.maximum(high, rewards[:, t]), high)
    return TargetView(probabilities, model)


@dataclass(frozen=True)
class PlayerSums:
    """Per-player totals over the evaluated decisions, shapes (n,): all an evaluation needs.

    ``decisions``; ``reward``: sum R; ``weight``: sum w; ``weight_sq``: sum w^2; ``ips``: sum
    w R; ``dr``: sum of the textbook DR terms sum_a pi q + w (R - q(A)) (so ``dr - ips`` is the
    model term C); ``dm``: sum of the model terms; ``unsupported``: decisions where the target
    gives probability to an arm without logging support.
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


def control_coefficients(y: FloatArray, d: FloatArray, controls: FloatArray, folds: int = CONTROL_FOLDS) -> FloatArray:
    """Cross-fitted control-variate coefficients, one row per player: shape (G, m).

    ``y`` (G,): the players' IPS totals, ``d`` (G,): their decisions, ``controls`` (G, m): their
    totals of m terms with mean zero under the logging policy. The players (in the given order)
    are split into ``folds`` groups by position modulo ``folds``; a player's coefficients are
    those that minimise the clustered variance of sum(y + controls b) / sum(d) on the *other*
    groups: b = argmin_b sum_i (e_i + c_i b)^2 over them, e_i = y_i - V d_i and c_i = controls_i
    - (sum controls / sum d) d_i their residuals around the ratio (least squares; 0 where the
    controls carry no information, e.g. a single training player).
    """
    g, m = controls.shape
    out = np.zeros((g, m))
    k = min(folds, g)
    if k < 2:
        return out
    group = np.arange(g) % k
    for f in range(k):
        train = group != f
        yt, dt, ct = y[train], d[train], controls[train]
        dsum = dt.sum()
        if dsum <= 0:
            continue
        e = yt - yt.sum() / dsum * dt
        c = ct - np.outer(dt, ct.sum(axis=0) / dsum)
        b, *_ = np.linalg.lstsq(c, -e, rcond=None)
        out[~train] = b
    return out


def dr_controls(s: PlayerSums, kind: str = "model+weight") -> FloatArray:
    """The players' control totals (G, m) of the DR estimate: the model term sum_j [sum_a pi_j(a)
    q_j(a) - w_j q_j(A_j)] and, with ``"model+weight"``, the weight term sum_j (1 - w_j) (the
    model term of the constant model q = 1)."""
    model = s.dr - s.ips
    if kind == "model":
        return model[:, None]
    return np.stack([model, s.decisions - s.weight], axis=1)


def summarise(sums: PlayerSums, *, dr: str = "model+weight") -> Evaluation:
    """The estimates from per-player totals (``player_sums``; any subset of players).

    ``dr``: ``"model+weight"`` (the default: both control variates, cross-fitted coefficients;
    see the module docstring), ``"model"`` (the model term's coefficient only, b_2 = 0),
    ``"classic"`` (the textbook DR, b = (1, 0): the sum of the per-decision DR terms / M). The
    standard error of DR treats the cross-fitted coefficients as fixed: they come from other
    players than the terms they multiply, and their own estimation error changes the variance
    by a relative O(1 / G).
    """
    if dr not in ("model+weight", "model", "classic"):
        raise ValueError(f"unknown DR variant {dr!r}")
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
    dr_est = None
    if ok:
        if dr == "classic":
            dr_num = s.dr
        else:
            controls = dr_controls(s, dr)
            dr_num = s.ips + (controls * control_coefficients(s.ips, s.decisions, controls)).sum(axis=1)
        dr_est = _ratio(dr_num, s.decisions, crit)
    return Evaluation(
        decisions=decisions,
        players=players,
        logged=_ratio(s.reward, s.decisions, crit),
        ips=_ratio(s.ips, s.decisions, crit) if ok else None,
        snips=_ratio(s.ips, s.weight, crit) if ok else None,
        dr=dr_est,
        dm=_ratio(s.dm, s.decisions, crit),
        ess=ess,
        unsupported_share=unsupported,
    )


def evaluate(log: LoggedDecisions, target: BanditConfig, context: FloatArray | None = None) -> Evaluation:
    """Evaluate ``target`` on ``log`` (``context``: as ``target_view``'s):
    ``summarise(player_sums(log, target_view(target, log, context=context)))``."""
    return summarise(player_sums(log, target_view(target, log, context=context)))
