"""Offline plans: the decisions of the next days as the policy would make them if no further
reward arrived.

A plan for days ``first_day .. first_day + days - 1`` starts from a player's history as it
stands (its basis) and decides each day in turn on that history plus the plan's own earlier
days, which have no reward (folded as unobserved: an arm chosen without a reward, as a live
decision whose reward is still missing). Its draws are the counter RNG's plan purposes
(``Purpose.PLAN``, ``PLAN_POSTERIOR``), so a plan is a pure function of (config, seed, player,
basis, first day, days, available arms, contexts) and is reproducible, and its draws are
independent of the live decisions' for the same days.

With context features (docs/context.md) each plan day is decided in the context known in advance
for it (its encoded columns; a feature not known is missing), the basis folded with each of its
decisions' contexts, and each earlier plan day enters the history with its own context.

``plan_one`` is the single-player path (the service) and ``plan`` the batch (the simulation
engine); a player's ``plan_one`` equals its row of ``plan`` bit for bit
(tests/core/test_plans.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from app.bandit.estimates import BoolArray, FloatArray, IntArray, State
from app.bandit.policy import Decision, PlayerDecision, Policy
from app.bandit.pooling import Prior, PriorBatch

__all__ = ["plan", "plan_one"]


def plan_one(
    policy: Policy, arms: Sequence[int], rewards: Sequence[float], observed: Sequence[bool], first_day: int,
    days: int, key: int, prior: Prior | PriorBatch | None = None, available: Sequence[bool] | None = None,
    context: Sequence[Sequence[float]] | None = None, plan_context: Sequence[Sequence[float]] | None = None,
) -> list[PlayerDecision]:
    """The plan of one player (key ``key``) whose history is (``arms``, ``rewards``,
    ``observed``): one decision per day from ``first_day`` on (see the module). ``context``: the
    history's encoded contexts (one list per decision), ``plan_context`` each plan day's (``days``
    lists); both needed by a policy with context features, ignored by any other."""
    arms, rewards, observed = list(arms), list(rewards), list(observed)
    contextual = bool(policy.context_columns)
    if contextual and (context is None or plan_context is None):
        raise ValueError("this policy has context features: pass the history's and each plan day's context")
    history = [list(c) for c in context] if contextual and context is not None else []
    out = []
    for i in range(days):
        day = first_day + i
        today = list(plan_context[i]) if contextual and plan_context is not None else None
        state = policy.fold_one(arms, rewards, observed, history) if contextual else policy.fold_one(arms, rewards, observed)
        d = policy.decide_one(state, day, *policy.draws_one(key, day, plan=True), prior=prior, available=available,
                              context=today)
        out.append(d)
        arms.append(d.arm)
        rewards.append(0.0)
        observed.append(False)
        if today is not None:
            history.append(today)
    return out


def plan(
    policy: Policy, state: State, first_day: int, days: int, keys: npt.NDArray[np.uint64],
    prior: Prior | PriorBatch | None = None, available: BoolArray | None = None,
    plan_context: FloatArray | None = None,
) -> list[Decision]:
    """``plan_one`` for a batch of players (``state`` their folded histories, with their
    contexts, ``keys`` their keys): the decisions of each plan day, with probabilities;
    ``plan_context`` (n, days, c): each player's encoded context of each plan day."""
    out = []
    n = keys.shape[0]
    no_reward: FloatArray = np.zeros(n)
    unobserved: BoolArray = np.zeros(n, dtype=bool)
    for i in range(days):
        day = first_day + i
        today = None if plan_context is None else plan_context[:, i]
        d = policy.decide(state, day, *policy.draws(keys, day, plan=True), prior=prior, available=available,
                          context=today)
        out.append(d)
        arms: IntArray = d.arms
        state = policy.update(state, arms, no_reward, unobserved, today)
    return out
