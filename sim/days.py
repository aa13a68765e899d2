"""The engine's day loops: what every cell of a chunk shares, and the loop that plays one cell.

``shared`` computes once per chunk what every cell shares: the runs' decision keys, both decision
uniforms of every day, the posterior draws' uniforms for sampling strategies, each simulator's
base-step and adjustment streams, its per-player arm shifts and, for a simulator with a context
model (sim/context.py), each run's context of every day (raw values and the arms' moderation),
encoded once per chunk for each set of declared features. ``play`` yields a cell's decisions and
rewards day by day; ``play_enrolled`` is its calendar-day loop for rolling enrollment.

A cell whose config is contextual (``Policy.contextual``) gets each day's encoded context in
``decide`` and ``update`` (the columns ``app.bandit.context.encode`` gives for the dict the
service takes, ``sim.context.features``); a non-contextual cell is played exactly as without a
context model, on the same (context-moved) rewards.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.bandit import (
    Decision,
    Policy,
    PriorBatch,
    decision_uniforms,
    fit_priors,
    player_keys,
    posterior_uniforms,
)
from app.bandit.config import RegressionOracleConfig
from sim.context import DayContexts, encode_days
from sim.field import play as field_play
from sim.simulators import Simulator

if TYPE_CHECKING:
    from sim.engine import Cell

__all__ = ["Shared", "context_columns", "enrollment_starts", "horizon_of", "play", "play_enrolled", "shared"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Shared:
    """What every cell of a chunk shares: decision uniforms (h, n), the posterior draws' uniforms
    by number of arms (h, n, K) for the cells whose strategy samples, each simulator's streams and
    its per-player arm shifts (None without heterogeneity); ``cohort``: the cohort size in cohort
    mode (the chunk's runs are whole cohorts), else None; ``refresh_days``: the prior's period.
    ``contexts`` / ``moderation``: each simulator's raw context values and the arms' range shifts
    by context (h, n, K) (None without a context model); ``encoded`` caches the encoded columns
    (h, n, c) per (simulator, declared features)."""

    u_coin: FloatArray
    u_pick: FloatArray
    u_draw: dict[int, FloatArray]
    streams: dict[Simulator, tuple[FloatArray, FloatArray]]
    shifts: dict[Simulator, FloatArray | None] | None = None
    cohort: int | None = None
    refresh_days: int = 1
    enroll_days: int = 1
    keys: npt.NDArray[np.uint64] | None = None  # the runs' decision keys (the field model's draws)
    contexts: dict[Simulator, DayContexts | None] = field(default_factory=dict)
    moderation: dict[Simulator, FloatArray | None] = field(default_factory=dict)
    encoded: dict[tuple[Simulator, tuple[object, ...]], FloatArray] = field(default_factory=dict)

    def day_moderation(self, sim: Simulator, t: int) -> FloatArray | None:
        """Day ``t``'s (1-based) range shifts by context, (n, K), or None."""
        m = self.moderation.get(sim)
        return None if m is None else m[t - 1]


def enrollment_starts(n: int, cohort: int, enroll_days: int) -> IntArray:
    """Each run's first calendar day, 0-based, for runs forming whole cohorts: the player at
    position p of its cohort starts on day floor(p * enroll_days / cohort), so a cohort enrolls
    evenly over ``enroll_days`` days (1: everyone on day 0)."""
    return (np.arange(n, dtype=np.int64) % cohort) * enroll_days // cohort


def shared(cells: Sequence[Cell], seed: int, run_ids: IntArray, cohort: int | None = None,
           refresh_days: int = 1, enroll_days: int = 1) -> Shared:
    horizon = horizon_of(cells)
    keys = player_keys(seed, [str(i) for i in run_ids.tolist()])
    u_coin = np.empty((horizon, run_ids.size))
    u_pick = np.empty((horizon, run_ids.size))
    for t in range(1, horizon + 1):
        u_coin[t - 1], u_pick[t - 1] = decision_uniforms(keys, t)
    u_draw = {}
    for k in sorted({c.config.n_arms for c in cells if Policy(c.config).samples}):
        u_draw[k] = np.stack([posterior_uniforms(keys, t, k) for t in range(1, horizon + 1)])
    sims = dict.fromkeys(c.simulator for c in cells)
    streams = {sim: sim.streams(seed, run_ids) for sim in sims}
    shifts = {sim: sim.shifts(seed, run_ids) for sim in sims}
    contexts = {sim: sim.contexts(seed, run_ids) for sim in sims}
    moderation = {sim: sim.moderation(contexts[sim]) for sim in sims}
    return Shared(u_coin, u_pick, u_draw, streams, shifts, cohort, refresh_days, enroll_days, keys,
                  contexts, moderation)


def horizon_of(cells: Sequence[Cell]) -> int:
    horizons = {c.simulator.horizon for c in cells}
    if len(horizons) != 1:
        raise ValueError("all cells must share one horizon")
    return horizons.pop()


def context_columns(cell: Cell, shared: Shared, policy: Policy) -> FloatArray | None:
    """The encoded context (h, n, c) a contextual cell decides with (encoded once per chunk for
    its simulator and declared features), None for a cell whose oracle is not contextual. A cell
    with context features in a simulator without a context model is refused."""
    if not policy.contextual:
        return None
    oracle = cell.config.oracle
    assert isinstance(oracle, RegressionOracleConfig)
    key = (cell.simulator, oracle.context)
    if key not in shared.encoded:
        ctx = shared.contexts.get(cell.simulator)
        if ctx is None:
            if oracle.context:
                raise ValueError(f"cell {cell.name!r} declares context features but its simulator has no context "
                                 "model (Simulator.context)")
            n = shared.u_coin.shape[1]
            shared.encoded[key] = np.zeros((shared.u_coin.shape[0], n, 0))
        else:
            shared.encoded[key] = encode_days(oracle.context, ctx)
    return shared.encoded[key]


def play(cell: Cell, shared: Shared, with_probabilities: bool = False) -> Iterator[tuple[Decision, FloatArray]]:
    """Yield (decision, rewards) for days 1..h of ``cell`` over the shared chunk; the only loop.
    The decisions carry their probabilities only if ``with_probabilities`` (the arms are the same).
    A cell with a ``Field`` is played by ``sim.field.play``."""
    if cell.field is not None:
        yield from field_play(cell, shared, with_probabilities)
        return
    policy = Policy(cell.config)
    steps, adjust = shared.streams[cell.simulator]
    shifts = None if shared.shifts is None else shared.shifts[cell.simulator]
    pooled = cell.config.pooling is not None
    if pooled and shared.cohort is None:
        raise ValueError(f"cell {cell.name!r} pools across players: run it in cohort mode")
    if shared.enroll_days > 1:
        yield from play_enrolled(cell, shared, policy, with_probabilities)
        return
    ctx = context_columns(cell, shared, policy)
    state = policy.init(steps.shape[1])
    draws = shared.u_draw.get(cell.config.n_arms) if policy.samples else None
    prior: PriorBatch | None = None
    for t in range(1, steps.shape[0] + 1):
        today = None if ctx is None else ctx[t - 1]
        d = policy.decide(state, t, shared.u_coin[t - 1], shared.u_pick[t - 1],
                          None if draws is None else draws[t - 1], prior, with_probabilities=with_probabilities,
                          context=today)
        rewards = cell.simulator.rewards(steps[t - 1], adjust[t - 1], d.arms, shifts,
                                         shared.day_moderation(cell.simulator, t))
        state = policy.update(state, d.arms, rewards, context=today)
        if pooled and t % shared.refresh_days == 0:
            assert shared.cohort is not None
            priors = fit_priors(cell.config, state, shared.cohort)
            prior = None if all(p is None for p in priors) else PriorBatch.of(cell.config, priors, shared.cohort)
        yield d, rewards


def play_enrolled(cell: Cell, shared: Shared, policy: Policy, with_probabilities: bool
                  ) -> Iterator[tuple[Decision, FloatArray]]:
    """``play`` for rolling enrollment (``enroll_days`` > 1, cohort mode): a calendar-day loop in
    which each player plays its study days 1..h from its start day (``enrollment_starts``) on; the
    players active on a calendar day decide as one batch, each on its own study day
    (``Policy.decide``'s per-row days), with the prior fitted at the end of the last refresh day
    from every player of the cohort with data. Yields the
    decisions by study day, as ``play`` does. A player's context is that of its study day."""
    assert shared.cohort is not None
    steps, adjust = shared.streams[cell.simulator]
    shifts = None if shared.shifts is None else shared.shifts[cell.simulator]
    h, n = steps.shape
    k = cell.config.n_arms
    ctx = context_columns(cell, shared, policy)
    starts = enrollment_starts(n, shared.cohort, shared.enroll_days)
    draws = shared.u_draw.get(k) if policy.samples else None
    arms = np.zeros((h, n), dtype=np.int64)
    rewards = np.zeros((h, n))
    forced = np.zeros((h, n), dtype=bool)
    reason = np.zeros((h, n), dtype=np.int8)
    probs = np.zeros((h, n, k)) if with_probabilities else None
    state = policy.init(n)
    prior: PriorBatch | None = None
    for c in range(1, int(starts.max()) + h + 1):  # calendar day c
        day = c - starts  # each player's study day
        idx = np.flatnonzero((day >= 1) & (day <= h))
        t = day[idx]
        row_ctx = None if ctx is None else ctx[t - 1, idx]
        whole = idx.size == n
        d = policy.decide(state if whole else policy.rows(state, idx), t, shared.u_coin[t - 1, idx],
                          shared.u_pick[t - 1, idx], None if draws is None else draws[t - 1, idx],
                          None if prior is None else prior if whole else prior.rows(idx),
                          with_probabilities=with_probabilities, context=row_ctx)
        mod = shared.moderation.get(cell.simulator)
        r = cell.simulator.rewards(steps[t - 1, idx], adjust[t - 1, idx], d.arms,
                                   None if shifts is None else shifts[idx], None if mod is None else mod[t - 1, idx])
        arms[t - 1, idx], rewards[t - 1, idx], forced[t - 1, idx], reason[t - 1, idx] = d.arms, r, d.forced, d.reason
        if probs is not None:
            assert d.probabilities is not None
            probs[t - 1, idx] = d.probabilities
        today = np.zeros(n, dtype=np.int64)
        observed = np.zeros(n, dtype=bool)
        today[idx], observed[idx] = d.arms, True
        today_ctx = None
        if row_ctx is not None:
            assert ctx is not None
            today_ctx = np.zeros((n, ctx.shape[2]))
            today_ctx[idx] = row_ctx
        state = policy.update(state, today, rewards[np.clip(c - 1 - starts, 0, h - 1), np.arange(n)], observed,
                              context=today_ctx)
        if cell.config.pooling is not None and c % shared.refresh_days == 0:
            priors = fit_priors(cell.config, state, shared.cohort)
            prior = None if all(p is None for p in priors) else PriorBatch.of(cell.config, priors, shared.cohort)
    for t in range(h):
        p = None if probs is None else probs[t]
        yield Decision(arms[t], None if p is None else p[np.arange(n), arms[t]], forced[t], p, reason[t]), rewards[t]
