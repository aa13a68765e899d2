"""The policy: forced exploration, then a strategy over an oracle's estimates.

``Policy(config)`` builds the strategy and oracle named by the config's ``kind`` tags from the
registries below and exposes the pure steps the service and the simulation engine share:

- ``init(n)``, ``update(state, arms, rewards, observed)``, ``fold(arms, rewards, observed)``:
  the oracle's state (see ``app.bandit.oracles``);
- ``decide(state, day, u_coin, u_pick, u_draw) -> Decision``: the arm for study day ``day``
  (1-based) and the probability the policy had of choosing it (``u_draw``, the posterior draws'
  uniforms of ``rng.posterior_uniforms``, only for a sampling strategy).

Decision rule, per player (``reason`` names the branch, see ``REASONS``):

0. With a floor f = ``min_propensity`` > 0: if ``u_coin < K f``, a uniform arm ("floor"); else
   the rule below with ``u_coin`` replaced by ``(u_coin - K f) / (1 - K f)`` (uniform again).
   So every arm's probability is ``f + (1 - K f) p_a``, p the rule's distribution. With f = 0
   nothing is rescaled: the decisions are those of the rule alone, bit for bit.
1. Forced exploration: while some arm has fewer than ``k = max(forced_pulls,
   strategy.min_pulls)`` observed rewards, choose arm a with probability
   ``(k - n_a)+ / sum_b (k - n_b)+`` (drawing without replacement from the remaining quota, i.e.
   a uniformly random order of the k pulls per arm when every reward arrives): "forced".
2. Otherwise explore with the strategy's probability e_t (``u_coin < e_t``): a uniform arm
   ("explore").
3. Otherwise the arm with the highest score, ties broken uniformly ("exploit").

A sampling strategy (Thompson) replaces steps 2 and 3: the arm with the largest posterior draw
("sample"; see ``app.bandit.thompson``), its distribution P(arm has the largest draw).

Unavailable arms (``available``, a mask over the batch and arm axes) and the fallback (reason
"fallback": the rule could not compute) are in ``app.bandit.available``.

The rule's distribution p is, in phase 1, the quota shares; else
``p_a = e_t / K + (1 - e_t) * [a is a maximiser] / (number of maximisers)`` (a sampling
strategy: its posterior probabilities). ``with_probabilities=False`` skips computing p (the
simulation engine's runs, which log nothing): the arms are the same. ``probabilities``
holds every arm's ``f + (1 - K f) p_a`` (just p_a when f = 0) and ``propensity`` the chosen arm's
entry (the same float).

The service decides for one player per request, where numpy's per-call overhead is nearly all
the cost; ``fold_one`` and ``decide_one`` are that single-player path, next to ``fold`` and
``decide``: the same operations in the same order on Python ints and floats (on one player's
``PlayerState``, with the oracles' and strategies' ``*_one`` methods and the float uniforms of
``rng.decision_uniform_pair``), so the same bits as the player's row of a batch. Every step is
pinned to its batch counterpart by tests/core/test_single_player.py.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit.available import by_day, fallback, unusable, unusable_one
from app.bandit.config import (
    BanditConfig,
    EDecrConfig,
    EGreedyConfig,
    KnowledgeGradientConfig,
    MeanOracleConfig,
    RegressionOracleConfig,
    ThompsonConfig,
    UCB1Config,
    UCBTConfig,
)
from app.bandit.context import encode
from app.bandit.contextual import ContextualRegressionOracle, regression_oracle
from app.bandit.decision import (
    EXPLOIT,
    EXPLORE,
    FALLBACK,
    FLOOR,
    FORCED,
    REASONS,
    RESTRICTED_SUFFIX,
    SAMPLE,
    Decision,
    PlayerDecision,
    reason_name,
)
from app.bandit.estimates import (
    Estimate,
    _maximum,
    _pick,
    _pick_one,
    _row_sum,
    _sum_one,
    columns_one,
)
from app.bandit.oracles import MeanOracle, Oracle, PlayerEstimate, PlayerState, RegressionOracle, State
from app.bandit.pooling import Prior, PriorBatch, as_batch, forced_threshold, posterior, posterior_one
from app.bandit.rng import (
    Purpose,
    decision_uniform_pair,
    decision_uniforms,
    posterior_uniform_list,
    posterior_uniforms,
)
from app.bandit.strategies import UCB1, UCBT, EDecr, EGreedy, KnowledgeGradient
from app.bandit.thompson import Thompson

__all__ = ["ORACLES", "REASONS", "RESTRICTED_SUFFIX", "STRATEGIES", "Decision", "PlayerDecision", "Policy", "reason_name"]

Strategy = EGreedy | EDecr | UCB1 | UCBT | Thompson | KnowledgeGradient
STRATEGIES: dict[str, type[Strategy]] = {
    EGreedyConfig.model_fields["kind"].default: EGreedy,
    EDecrConfig.model_fields["kind"].default: EDecr,
    UCB1Config.model_fields["kind"].default: UCB1,
    UCBTConfig.model_fields["kind"].default: UCBT,
    ThompsonConfig.model_fields["kind"].default: Thompson,
    KnowledgeGradientConfig.model_fields["kind"].default: KnowledgeGradient,
}
ORACLES: dict[str, type[Oracle]] = {
    MeanOracleConfig.model_fields["kind"].default: MeanOracle,
    RegressionOracleConfig.model_fields["kind"].default: RegressionOracle,
}

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class Policy:
    def __init__(self, config: BanditConfig) -> None:
        self.config = config
        self.strategy: Strategy = STRATEGIES[config.strategy.kind](config.strategy)  # type: ignore[arg-type]
        # context, indicator arm effects or interactions: the contextual oracle (app.bandit.contextual);
        # else the paper's, and any context passed is ignored (the mean oracle ignores context).
        self.contextual = isinstance(config.oracle, RegressionOracleConfig) and config.oracle.contextual
        self.oracle: Oracle = (regression_oracle(config.oracle, config.arm_values)  # type: ignore[arg-type]
                               if self.contextual else ORACLES[config.oracle.kind](config.oracle, config.arm_values))  # type: ignore[arg-type]
        self.forced_pulls = max(config.forced_pulls, self.strategy.min_pulls)

    @property
    def n_arms(self) -> int:
        return self.config.n_arms

    @property
    def samples(self) -> bool:
        """Whether ``decide`` needs ``u_draw`` (the strategy draws from a posterior)."""
        return bool(self.strategy.samples)

    def draws(
        self, keys: npt.NDArray[np.uint64], day: int, plan: bool = False
    ) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """The decision's uniforms for players with these keys on ``day``: ``(u_coin, u_pick,
        u_draw)``, ``decide``'s arguments after the day (u_draw None unless the strategy samples);
        ``plan``: an offline plan's draws instead."""
        pair, posterior = (Purpose.PLAN, Purpose.PLAN_POSTERIOR) if plan else (Purpose.DECISION, Purpose.POSTERIOR)
        u_coin, u_pick = decision_uniforms(keys, day, pair)
        return u_coin, u_pick, posterior_uniforms(keys, day, self.n_arms, posterior) if self.samples else None

    def draws_one(self, key: int, day: int, plan: bool = False) -> tuple[float, float, list[float] | None]:
        """``draws`` for one player whose key is the int ``key`` (the same floats); ``plan``: an
        offline plan's draws (``Purpose.PLAN``, ``PLAN_POSTERIOR``) instead of the decision's."""
        pair, posterior = (Purpose.PLAN, Purpose.PLAN_POSTERIOR) if plan else (Purpose.DECISION, Purpose.POSTERIOR)
        u_coin, u_pick = decision_uniform_pair(key, day, pair)
        return u_coin, u_pick, posterior_uniform_list(key, day, self.n_arms, posterior) if self.samples else None

    @property
    def context_columns(self) -> int:
        """The number of encoded context columns a decision's context has (0: none)."""
        return self.oracle.n_context if isinstance(self.oracle, ContextualRegressionOracle) else 0

    def encode_context(self, values: dict[str, Any] | None, strict: bool = True) -> list[float]:
        """A decision's context (feature name -> value, None or absent: missing) as the oracle's
        columns (``app.bandit.context.encode``; raises ``ContextError``, or with ``strict=False``
        reads what it does not accept as missing). [] without features."""
        oracle = self.config.oracle
        features = oracle.context if isinstance(oracle, RegressionOracleConfig) else ()
        return encode(features, values or {}, strict)

    def init(self, n: int) -> State:
        return self.oracle.init(n)

    def update(
        self, state: State, arms: IntArray, rewards: FloatArray, observed: BoolArray | None = None,
        context: FloatArray | None = None,
    ) -> State:
        """One day's observations; ``context`` (n, c): the encoded context of each row's decision
        (``encode_context``), used by a contextual oracle only."""
        if observed is None:
            observed = np.ones(arms.shape, dtype=bool)
        if self.contextual:
            return self.oracle.update(state, arms, rewards, observed, context)  # type: ignore[call-arg]
        return self.oracle.update(state, arms, rewards, observed)

    def fold(self, arms: IntArray, rewards: FloatArray, observed: BoolArray, context: FloatArray | None = None) -> State:
        """The state after whole histories; ``context`` (n, T, c), each decision's context."""
        if self.contextual:
            return self.oracle.fold(arms, rewards, observed, context)  # type: ignore[call-arg]
        return self.oracle.fold(arms, rewards, observed)

    def rows(self, state: State, idx: IntArray) -> State:
        """The state of the players (rows) ``idx``: a batch of its own, to decide for them alone."""
        return self.oracle.rows(state, idx)

    def decide(
        self, state: State, day: int | IntArray, u_coin: FloatArray, u_pick: FloatArray,
        u_draw: FloatArray | None = None, prior: Prior | PriorBatch | None = None, *,
        with_probabilities: bool = True, available: BoolArray | None = None, context: FloatArray | None = None,
    ) -> Decision:
        """The decisions of day ``day``; ``prior`` (one ``Prior`` for every row, or a
        ``PriorBatch`` of one per row) replaces the oracle's estimates by the pooled posterior's
        (``app.bandit.pooling``); None decides from each player's own observations alone.

        ``available`` (n, K) bool: the arms each row may choose (None: all; a row needs at least
        one). A row with fewer arms is decided by the rule on the sub-problem of its available
        arms (see ``restricted``); the others are decided exactly as without ``available``.
        With probabilities, a row whose distribution is not finite is replaced by the fallback
        (``fallback``). ``context`` (n, c): today's encoded context per row (a contextual oracle
        needs it when it has context features; any other oracle ignores it). ``day``: every row's
        study day, or (n,) ints, each row's own (``available.by_day``)."""
        if np.any(np.asarray(day) < 1):
            raise ValueError("day is 1-based")
        if self.strategy.samples and u_draw is None:
            raise ValueError("a sampling strategy needs u_draw, the posterior uniforms (rng.posterior_uniforms)")
        with np.errstate(invalid="ignore", over="ignore"):  # a non-finite fit: the fallback below
            if self.contextual:
                est = self.oracle.estimate(state, self.strategy.needs_stderr, context)  # type: ignore[call-arg]
            else:
                est = self.oracle.estimate(state, with_stderr=self.strategy.needs_stderr)
            pulls: Any = self.forced_pulls
            if prior is not None:
                batch = as_batch(self.config, prior)
                est = posterior(self.oracle, state, est, batch, self.strategy.needs_stderr, context)
                pulls = forced_threshold(self.forced_pulls, self.config, batch)
        if available is not None and available.all():
            available = None
        arms, probabilities, forced, reason = by_day(self._rule, self.config, est, state["count"], pulls, day, u_coin,
                                                     u_pick, u_draw, available, with_probabilities,
                                                     self.strategy.per_row_days)
        bad = np.asarray(unusable(est) & ~forced)
        if probabilities is not None:
            bad = bad | ~np.isfinite(probabilities).all(axis=1)
        if bad.any():
            mask = np.ones((arms.shape[0], self.n_arms), dtype=bool) if available is None else available
            f_arms, f_probabilities = self.fallback(u_pick, mask)
            arms = np.where(bad, f_arms, arms)
            if probabilities is not None:
                probabilities = np.where(bad[:, None], f_probabilities, probabilities)
            reason = np.where(bad, np.int8(FALLBACK), reason)
        propensity = None if probabilities is None else probabilities[np.arange(arms.shape[0]), arms]
        return Decision(arms, propensity, forced, probabilities, reason)

    def fallback(self, u_pick: FloatArray, available: BoolArray) -> tuple[IntArray, FloatArray]:
        """The fallback decision where the rule cannot compute (``available.fallback``)."""
        return fallback(u_pick, available)

    def _rule(
        self, est: Estimate, count: IntArray, pulls: Any, day: int | IntArray, u_coin: FloatArray, u_pick: FloatArray,
        u_draw: FloatArray | None, arm_values: tuple[float, ...], floor: float, with_probabilities: bool,
    ) -> tuple[IntArray, FloatArray | None, BoolArray, npt.NDArray[np.int8]]:
        """The decision rule (module docstring) over the arms of ``arm_values`` (all K, or a
        row group's available ones): (arms, probabilities or None, forced, reason)."""
        k = len(arm_values)
        if floor:  # u_coin < K f: the floor's uniform arm; else the rule below on u_coin rescaled
            kf = k * floor
            floored = u_coin < kf
            u_coin = (u_coin - kf) / (1.0 - kf) if kf < 1.0 else np.zeros_like(u_coin)
        uniform = np.minimum((u_pick * k).astype(np.int64), k - 1)
        quota = np.maximum(pulls - count, 0).astype(np.float64)
        quota_total = _row_sum(quota)
        forced = quota_total > 0
        probabilities: FloatArray | None = None
        if self.strategy.samples:
            assert u_draw is not None
            arms = self.strategy.choose(est, arm_values, u_draw, u_pick)  # type: ignore[union-attr]
            if with_probabilities:  # the distribution where the forced phase does not override it
                probabilities = self.strategy.distribution(est, arm_values, ~forced)  # type: ignore[union-attr]
            reason = np.full(arms.shape, SAMPLE, dtype=np.int8)
        else:
            arms, probabilities, reason = self._explore_or_exploit(est, day, u_coin, u_pick, uniform,
                                                                   with_probabilities)

        if forced.any():
            forced_arm = _pick(quota, quota_total, u_pick)
            arms = np.where(forced, forced_arm, arms)
            if probabilities is not None:
                share = quota / np.where(forced, quota_total, 1.0)[:, None]
                probabilities = np.where(forced[:, None], share, probabilities)
            reason = np.where(forced, np.int8(FORCED), reason)
        if floor:
            arms = np.where(floored, uniform, arms)
            if probabilities is not None:
                probabilities = floor + (1.0 - kf) * probabilities
            reason = np.where(floored, np.int8(FLOOR), reason)
        return arms, probabilities, forced, reason

    def _explore_or_exploit(
        self, est: Estimate, day: int | IntArray, u_coin: FloatArray, u_pick: FloatArray, uniform: IntArray,
        with_probabilities: bool = True,
    ) -> tuple[IntArray, FloatArray | None, npt.NDArray[np.int8]]:
        """Steps 2 and 3 of the rule: (arms, p over the arms (n, K) or None, reason)."""
        k = est.value.shape[1]
        # a strategy gets (n,) days only where it takes them (``per_row_days``; available.by_day)
        scores = self.strategy.scores(est, day)  # type: ignore[union-attr, arg-type]
        scores = np.where(np.isnan(scores), -np.inf, scores)
        top = scores[:, 0]
        for a in range(1, k):
            top = np.maximum(top, scores[:, a])
        best = (scores == top[:, None]).astype(np.float64)
        n_best = _row_sum(best)
        greedy = _pick(best, n_best, u_pick)

        e: Any = self.strategy.explore_probability(day)  # type: ignore[arg-type]  # (n,) for per-row days
        explore = u_coin < e
        arms = np.where(explore, uniform, greedy)
        if not with_probabilities:
            return arms, None, np.where(explore, np.int8(EXPLORE), np.int8(EXPLOIT))
        # e = 0: e / k + (1 - e) * x is x exactly, so skip those two passes
        if isinstance(e, np.ndarray):
            e = e[:, None]
        probabilities = best / n_best[:, None] if np.all(e == 0.0) else e / k + (1.0 - e) * best / n_best[:, None]
        return arms, probabilities, np.where(explore, np.int8(EXPLORE), np.int8(EXPLOIT))

    def fold_one(self, arms: Sequence[int], rewards: Sequence[float], observed: Sequence[bool],
                 context: Sequence[Sequence[float]] | None = None) -> PlayerState:
        """``fold`` for one player's history (sequences of length T; ``context``: T lists of the
        encoded context columns); see the module docstring."""
        if self.contextual:
            return self.oracle.fold_one(arms, rewards, observed, context)  # type: ignore[call-arg]
        return self.oracle.fold_one(arms, rewards, observed)

    def decide_one(
        self, state: PlayerState, day: int, u_coin: float, u_pick: float, u_draw: Sequence[float] | None = None,
        prior: Prior | PriorBatch | None = None, available: Sequence[bool] | None = None,
        context: Sequence[float] | None = None,
    ) -> PlayerDecision:
        """``decide`` for one player (a ``PlayerState`` and float uniforms), step by step.

        During forced exploration the batch path's estimate and greedy choice are discarded, so
        they are not computed. With a ``prior`` (a ``Prior``, or a one-row ``PriorBatch`` made once
        with ``PriorBatch.of(config, [prior])`` to reuse) the posterior is the batch code's on a
        batch of one (``pooling.posterior_one``). ``available`` (K bools, None: all) restricts the
        choice as ``decide``'s; the reason's name then ends with ``RESTRICTED_SUFFIX``. A rule
        that cannot compute (a non-finite distribution, or an arithmetic error the batch path
        meets as NaN) gives the fallback (``fallback_one``). ``context``: today's encoded
        context (a list of floats), as ``decide``'s row.
        """
        if day < 1:
            raise ValueError("day is 1-based")
        if self.strategy.samples and u_draw is None:
            raise ValueError("a sampling strategy needs u_draw, the posterior uniforms (rng.posterior_uniform_list)")
        pulls = self.forced_pulls
        batch = None if prior is None else as_batch(self.config, prior)
        if batch is not None:
            pulls = int(forced_threshold(self.forced_pulls, self.config, batch)[0, 0])
        k = self.n_arms
        cols = None if available is None or all(available) else [a for a in range(k) if available[a]]
        if cols is not None and not cols:
            raise ValueError("at least one arm must be available")
        try:
            if cols is None:
                d = self._rule_one(state, state["count"], pulls, batch, day, u_coin, u_pick, u_draw,
                                   self.config.arm_values, self.config.min_propensity, None, context)
            else:
                sub = self._rule_one(state, [state["count"][c] for c in cols], pulls, batch, day, u_coin, u_pick,
                                     None if u_draw is None else [u_draw[c] for c in cols],
                                     tuple(self.config.arm_values[c] for c in cols),
                                     min(self.config.min_propensity, 1.0 / len(cols)), cols, context)
                full = [0.0] * k
                for c, p in zip(cols, sub.probabilities, strict=True):
                    full[c] = p
                d = PlayerDecision(cols[sub.arm], sub.propensity, sub.forced, tuple(full),
                                   sub.reason + RESTRICTED_SUFFIX)
            if all(math.isfinite(p) for p in d.probabilities):
                return d
            forced = d.forced
        except (ArithmeticError, ValueError):  # the batch path's forced flag is the quota's alone
            counts = state["count"] if cols is None else [state["count"][c] for c in cols]
            forced = any(pulls - c > 0 for c in counts)
        return self.fallback_one(u_pick, available, forced)

    def fallback_one(self, u_pick: float, available: Sequence[bool] | None = None,
                     forced: bool = False) -> PlayerDecision:
        """``fallback`` for one player (``available`` None: all arms): reason ``fallback``."""
        k = self.n_arms
        weights = [1.0] * k if available is None else [1.0 if ok else 0.0 for ok in available]
        total = _sum_one(weights)
        arm = _pick_one(weights, total, u_pick)
        probabilities = tuple(w / total for w in weights)
        restricted = available is not None and not all(available)
        return PlayerDecision(arm, probabilities[arm], forced, probabilities, reason_name(FALLBACK, restricted))

    def _rule_one(
        self, state: PlayerState, count: Sequence[int], pulls: int, batch: PriorBatch | None, day: int,
        u_coin: float, u_pick: float, u_draw: Sequence[float] | None, arm_values: tuple[float, ...],
        floor: float, cols: list[int] | None, context: Sequence[float] | None = None,
    ) -> PlayerDecision:
        """``_rule`` for one player over the arms of ``arm_values`` (``cols``: their indices among
        the K arms, None: all); the arm and probabilities are over those arms."""
        k = len(arm_values)
        kf = k * floor
        uniform = min(int(u_pick * k), k - 1)

        def estimate(with_stderr: bool) -> PlayerEstimate:
            est = self._estimate_one(state, with_stderr, batch, context)
            if unusable_one(est):
                raise ArithmeticError("the oracle's estimate is not usable")
            return est if cols is None else columns_one(est, cols)

        quota = [float(max(pulls - c, 0)) for c in count]
        quota_total = _sum_one(quota)
        forced = quota_total > 0
        if forced:  # the batch path's forced pull overrides whatever it chose otherwise
            arm, reason = _pick_one(quota, quota_total, u_pick), "forced"
            probabilities = [q / quota_total for q in quota]
        elif self.strategy.samples:
            est = estimate(True)
            assert u_draw is not None
            probabilities = self.strategy.distribution_one(est, arm_values)  # type: ignore[union-attr]
            arm = self.strategy.choose_one(est, arm_values, list(u_draw), u_pick)  # type: ignore[union-attr]
            reason = "sample"
        else:
            est = estimate(self.strategy.needs_stderr)
            scores = [-math.inf if s != s else s for s in self.strategy.scores_one(est, day)]  # type: ignore[union-attr]
            top = scores[0]
            for s in scores[1:]:
                top = _maximum(top, s)
            best = [1.0 if s == top else 0.0 for s in scores]
            n_best = _sum_one(best)
            e = float(self.strategy.explore_probability(day))
            coin = u_coin if not floor else (u_coin - kf) / (1.0 - kf) if kf < 1.0 else 0.0
            if coin < e:
                arm, reason = uniform, "explore"
            else:
                arm, reason = _pick_one(best, n_best, u_pick), "exploit"
            probabilities = [e / k + (1.0 - e) * b / n_best for b in best]
        if floor:
            if u_coin < kf:
                arm, reason = uniform, "floor"
            probabilities = [floor + (1.0 - kf) * p for p in probabilities]
        return PlayerDecision(arm, probabilities[arm], forced, tuple(probabilities), reason)

    def _estimate_one(self, state: PlayerState, with_stderr: bool, prior: PriorBatch | None,
                      context: Sequence[float] | None = None) -> PlayerEstimate:
        if prior is None:
            if self.contextual:
                return self.oracle.estimate_one(state, with_stderr, context)  # type: ignore[call-arg]
            return self.oracle.estimate_one(state, with_stderr=with_stderr)
        return posterior_one(self.oracle, state, prior, with_stderr, context)
