"""Field realities in simulation: unavailable arms, undelivered decisions and offline spells.

``Field`` holds the rates; ``Field.draws`` gives, per player and day, a function of (seed, player,
day) only (the counter RNG's ``Purpose.FIELD`` and ``FIELD_ARMS`` streams on the decision keys, so
independent of chunks, batches and cells):

- ``available`` (h, n, K): arm a is unavailable on a day with probability ``unavailable[a]``
  (independently per arm; a day with none available has all available);
- ``delivered`` (h, n): a decision is undelivered with probability ``undelivered``; with
  ``ignore_undelivered`` (the experiment's ``undelivered: "ignore"``) its reward is folded as
  unobserved, else learnt (intent-to-treat). The reward itself is the simulator's for the arm
  either way;
- ``offline`` (h, n): the backend cannot reach Stride. On an online day after day 1 a spell of
  ``spell_days`` days starts with the probability that makes ``offline_share`` of the days
  offline in the long run (``s = share / (L (1 - share))``, after an online day); a spell runs on
  to its end even past the horizon.

``play`` is the engine's day loop for a cell with a ``Field``: on an offline day the decision is
the one of the plan the backend fetched at the end of its last online day (``app.bandit.plans``:
the state then, the plan's own draws, the availability of the spell's first day), and the rewards
of the spell are folded in day order, as the service has them once the backend records the plan's
decisions and posts the rewards when it is back. The replay's field mode does the same through
the API (``sim.replay.field``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from app.bandit import Decision, Policy, decision_uniforms, posterior_uniforms
from app.bandit.oracles import where_rows
from app.bandit.rng import Purpose

if TYPE_CHECKING:
    from sim.engine import Cell, Shared

__all__ = ["Field", "FieldDraws", "play"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class FieldDraws:
    """One chunk's field realities (see the module): available (h, n, K), delivered and offline (h, n)."""

    available: BoolArray
    delivered: BoolArray
    offline: BoolArray


@dataclass(frozen=True)
class Field:
    unavailable: tuple[float, ...] = ()  # per arm (empty: every arm always available)
    undelivered: float = 0.0
    ignore_undelivered: bool = False
    offline_share: float = 0.0
    spell_days: int = 3

    def __post_init__(self) -> None:
        for name, rate in (("undelivered", self.undelivered), *((f"unavailable[{a}]", p)
                                                               for a, p in enumerate(self.unavailable))):
            if not 0.0 <= rate <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {rate}")
        if not 0.0 <= self.offline_share < 1.0:
            raise ValueError("offline_share must be in [0, 1)")
        if not 1 <= self.spell_days <= 14:
            raise ValueError("spell_days must be in 1..14 (a plan's longest)")

    @property
    def spell_start(self) -> float:
        share = self.offline_share
        return share / (self.spell_days * (1.0 - share)) if share else 0.0

    def draws(self, keys: npt.NDArray[np.uint64], horizon: int, k: int) -> FieldDraws:
        if self.unavailable and len(self.unavailable) != k:
            raise ValueError(f"unavailable needs one probability per arm ({k})")
        n = keys.shape[0]
        available = np.ones((horizon, n, k), dtype=bool)
        delivered = np.ones((horizon, n), dtype=bool)
        offline = np.zeros((horizon, n), dtype=bool)
        remaining = np.zeros(n, dtype=np.int64)
        before = np.zeros(n, dtype=bool)  # offline the day before: a spell starts after an online day
        p = np.asarray(self.unavailable, dtype=np.float64) if self.unavailable else None
        for t in range(1, horizon + 1):
            u_deliver, u_offline = decision_uniforms(keys, t, Purpose.FIELD)
            delivered[t - 1] = u_deliver >= self.undelivered
            if p is not None:
                up = posterior_uniforms(keys, t, k, Purpose.FIELD_ARMS) >= p
                available[t - 1] = np.where(up.any(axis=1, keepdims=True), up, True)
            start = (remaining == 0) & (u_offline < self.spell_start) & (t > 1) & ~before
            remaining = np.where(start, self.spell_days, remaining)
            offline[t - 1] = before = remaining > 0
            remaining = np.maximum(remaining - 1, 0)
        return FieldDraws(available, delivered, offline)


def play(cell: Cell, shared: Shared, with_probabilities: bool = False) -> Iterator[tuple[Decision, FloatArray]]:
    """The engine's ``_play`` for a cell with a ``Field`` (see the module); decisions on offline
    days are the plans' (their ``reason`` the plan's, their draws the plan's)."""
    field = cell.field
    assert field is not None and shared.keys is not None
    if cell.config.pooling is not None:
        raise ValueError("the field model does not run pooled cells")
    policy = Policy(cell.config)
    if policy.contextual:  # an offline plan's days have no context yet (the service refuses it too)
        raise ValueError("the field model does not run contextual cells (offline plans take no context)")
    steps, adjust = shared.streams[cell.simulator]
    shifts = None if shared.shifts is None else shared.shifts[cell.simulator]
    keys = shared.keys
    fd = field.draws(keys, steps.shape[0], cell.config.n_arms)
    state = policy.init(steps.shape[1])
    basis = state
    plan_available = fd.available[0]
    draws = shared.u_draw.get(cell.config.n_arms) if policy.samples else None
    was_offline = np.zeros(steps.shape[1], dtype=bool)
    for t in range(1, steps.shape[0] + 1):
        available = fd.available[t - 1]
        d = policy.decide(state, t, shared.u_coin[t - 1], shared.u_pick[t - 1],
                          None if draws is None else draws[t - 1], with_probabilities=with_probabilities,
                          available=available)
        offline = fd.offline[t - 1]
        if offline.any():
            starting = offline & ~was_offline
            basis = where_rows(starting, state, basis)  # the state when the backend fetched the plan
            plan_available = np.where(starting[:, None], available, plan_available)
            p = policy.decide(basis, t, *policy.draws(keys, t, plan=True), with_probabilities=with_probabilities,
                              available=plan_available)
            d = Decision(
                np.where(offline, p.arms, d.arms),
                None if d.propensity is None or p.propensity is None else np.where(offline, p.propensity, d.propensity),
                np.where(offline, p.forced, d.forced),
                None if d.probabilities is None or p.probabilities is None
                else np.where(offline[:, None], p.probabilities, d.probabilities),
                np.where(offline, p.reason, d.reason),
            )
        was_offline = offline
        rewards = cell.simulator.rewards(steps[t - 1], adjust[t - 1], d.arms, shifts,
                                         shared.day_moderation(cell.simulator, t))
        observed = fd.delivered[t - 1] if field.ignore_undelivered else None
        state = policy.update(state, d.arms, rewards, observed)
        yield d, rewards
