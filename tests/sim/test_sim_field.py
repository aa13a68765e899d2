"""The engine's field model (sim.field): no faults is the plain engine bit for bit; unavailable
arms are never chosen; offline days take the plan fetched before the spell (the core's plan on
the history then); undelivered rewards are not learnt under "ignore"; chunks change nothing."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.bandit import Policy, player_key, player_keys
from app.bandit.plans import plan_one
from sim.engine import Cell, run, trajectories
from sim.experiments import cell, simulator
from sim.field import Field
from sim.simulators import BLOCK

BASE = cell("egreedy_reg", simulator("stationary"), False, min_propensity=0.05)
FIELD = Field(unavailable=(0.2, 0.1, 0.3), undelivered=0.15, ignore_undelivered=True, offline_share=0.1, spell_days=3)


def _with(field: Field, base: Cell = BASE) -> Cell:
    return dataclasses.replace(base, field=field)


def test_no_faults_is_the_plain_engine() -> None:
    ids = list(range(40))
    plain = trajectories(BASE, 5, ids)
    none = trajectories(_with(Field()), 5, ids)
    for name in ("arms", "rewards", "propensity", "probabilities", "reason"):
        assert getattr(plain, name).tobytes() == getattr(none, name).tobytes(), name
    assert none.planned is not None and not none.planned.any()


def test_the_draws_are_reproducible_and_have_their_rates() -> None:
    keys = player_keys(3, [str(i) for i in range(2000)])
    a, b = FIELD.draws(keys, 70, 3), FIELD.draws(keys[:500], 70, 3)
    assert a.offline[:, :500].tobytes() == b.offline.tobytes() and a.available[:, :500].tobytes() == b.available.tobytes()
    assert abs(a.offline.mean() - 0.1) < 0.02 and abs((~a.delivered).mean() - 0.15) < 0.01
    assert np.allclose((~a.available).mean(axis=(0, 1)), (0.2, 0.1, 0.3), atol=0.01)
    assert not a.offline[0].any()  # the backend was online on day 1


def test_offline_days_take_the_plan_and_unavailable_arms_are_never_chosen() -> None:
    ids = list(range(30))
    c = _with(FIELD)
    tr = trajectories(c, 5, ids)
    assert tr.planned is not None and tr.available is not None and tr.planned.any()
    policy = Policy(c.config)
    chosen_ok = np.take_along_axis(tr.available, tr.arms[:, :, None], axis=2)[:, :, 0]
    assert chosen_ok[~tr.planned].all()
    checked = 0
    for j in range(len(ids)):
        days = tr.planned[j]
        for t in map(int, np.flatnonzero(days & ~np.concatenate([[False], days[:-1]]))):  # spell starts, 0-based
            length = int(np.argmin(np.append(days[t:], False)))
            hist_arms = tr.arms[j, :t].tolist()
            rewards = tr.rewards[j, :t].tolist()
            observed = [True] * t
            if FIELD.ignore_undelivered:
                delivered = FIELD.draws(player_keys(5, [str(ids[j])]), 70, 3).delivered[:t, 0]
                observed = delivered.tolist()
            mask = tr.available[j, t].tolist()
            want = plan_one(policy, hist_arms, rewards, observed, t + 1, length, player_key(5, str(ids[j])),
                            available=None if all(mask) else mask)
            for i, w in enumerate(want):
                assert (int(tr.arms[j, t + i]), tuple(tr.probabilities[j, t + i].tolist())) == (w.arm, w.probabilities)
                checked += 1
    assert checked > 10


def test_ignore_undelivered_folds_those_rewards_as_unobserved() -> None:
    ids = list(range(20))
    c = _with(Field(undelivered=0.3, ignore_undelivered=True))
    tr = trajectories(c, 7, ids)
    learnt = trajectories(_with(Field(undelivered=0.3)), 7, ids)
    assert tr.arms.tobytes() != learnt.arms.tobytes()
    policy = Policy(c.config)
    delivered = c.field.draws(player_keys(7, [str(i) for i in ids]), 70, 3).delivered  # type: ignore[union-attr]
    for j in (0, 7, 13):
        for t in (10, 40, 69):
            state = policy.fold_one(tr.arms[j, :t].tolist(), tr.rewards[j, :t].tolist(), delivered[:t, j].tolist())
            d = policy.decide_one(state, t + 1, *policy.draws_one(player_key(7, str(ids[j])), t + 1))
            assert (d.arm, d.probabilities) == (int(tr.arms[j, t]), tuple(tr.probabilities[j, t].tolist()))


@pytest.mark.slow
def test_chunks_do_not_change_a_field_run() -> None:
    c = _with(FIELD)
    a = run([c], 2, 2 * BLOCK, chunk=BLOCK, keep_arms=True)[0]
    b = run([c], 2, 2 * BLOCK, chunk=2 * BLOCK, keep_arms=True)[0]
    assert (a.overall, a.last7) == (b.overall, b.last7)
    assert a.arms is not None and b.arms is not None and a.arms.tobytes() == b.arms.tobytes()
