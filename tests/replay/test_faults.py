"""Each fault option exercised through the API and checked; the read-back check fails loudly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from app.bandit import BanditConfig
from sim.engine import Cell
from sim.experiments import cell, simulator
from sim.replay.checks import core_check
from sim.replay.client import StrideClient
from sim.replay.faults import Faults
from sim.replay.run import run_replay
from sim.replay.runner import ReplayCheckError, read_back, replay_cell

REG = cell("egreedy_reg", simulator("pattern"), False)
UCBT = cell("ucbt", simulator("stationary"), True)
# The fault semantics do not need the paper's 70 days: 35 keep CI fast.
SHORT = dataclasses.replace(REG, simulator=dataclasses.replace(REG.simulator, horizon=35))


def test_plan_is_deterministic_exclusive_and_near_its_rates() -> None:
    f = Faults(skip=0.1, drop=0.1, late=0.2, retry=0.3, duplicate=0.25)
    a, b = f.plan(5, 200, 70), f.plan(5, 200, 70)
    assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in a.counts())
    assert not (a.skip & (a.drop | a.late | a.retry | a.duplicate)).any()
    assert not (a.drop & (a.late | a.duplicate)).any()
    n = 200 * 70
    assert abs(a.skip.mean() - 0.1) < 0.015
    assert abs(a.retry.sum() / (n - a.skip.sum()) - 0.3) < 0.02
    assert not Faults().plan(5, 10, 70).skip.any()
    with pytest.raises(ValueError, match="skip"):
        Faults(skip=1.5)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("faults", "exercised"),
    [
        (Faults(skip=0.25), "skipped_days"),
        (Faults(drop=0.25), "dropped_rewards"),
        (Faults(late=0.3), "late_rewards"),
        (Faults(retry=0.4), "retried_next_arm"),
        (Faults(duplicate=0.4), "duplicate_rewards"),
    ],
    ids=["skip", "drop", "late", "retry", "duplicate"],
)
def test_each_fault_is_exercised_and_the_service_keeps_its_promises(inprocess, faults: Faults, exercised: str) -> None:
    async def go(client: StrideClient):
        # Raises ReplayCheckError if a retried next-arm differs, a duplicate is not an idempotent
        # 200, a study day is wrong or the history read back differs from what was sent.
        return await replay_cell(client, SHORT, n_players=3, seed=11, faults=faults)

    result = inprocess(go)
    assert result.checks[exercised] > 5
    others = {k: v for k, v in result.checks.items() if k != exercised}
    assert set(others.values()) == {0}
    total, bad = core_check(result)
    assert total == result.decisions and bad == []
    if exercised == "skipped_days":
        assert result.decisions == 3 * 35 - result.checks["skipped_days"]
        # a skip leaves a gap in the calendar, not in the study days
        for log in result.logs:
            assert [d.day for d in log] == list(range(1, len(log) + 1))
            assert len({d.date for d in log}) == len(log)
    if exercised in ("dropped_rewards", "skipped_days"):
        rewards = result.rewards_by_calendar_day()
        assert np.isnan(rewards).sum() == result.checks[exercised]


def test_all_faults_together_in_a_multi_cell_run(inprocess) -> None:
    faults = Faults(skip=0.1, drop=0.05, late=0.15, retry=0.2, duplicate=0.2)

    async def go(client: StrideClient) -> dict:
        return await run_replay(client, [REG, UCBT], n_players=2, seed=4, faults=faults, progress=False)

    doc = inprocess(go)
    assert doc["failures"] == []
    assert doc["equivalence"] is None  # faults change what the service knows: no engine comparison
    assert doc["core_check"]["decisions"] > 0 and doc["core_check"]["mismatches"] == 0
    assert min(doc["faults"]["exercised"].values()) > 0
    assert doc["faults"]["exercised"]["skipped_days"] == doc["faults"]["planned"]["skip"] * 1


def test_late_rewards_are_used_once_they_arrive(inprocess) -> None:
    """The core recomputation distinguishes 'known at decision time' from 'known at the end'."""

    async def go(client: StrideClient):
        return await replay_cell(client, SHORT, n_players=3, seed=12, faults=Faults(late=0.5))

    result = inprocess(go)
    late = [d for log in result.logs for d in log if not all(d.known_before)]
    assert late, "some decisions must have been made with a reward still missing"
    for log in result.logs:  # pretend every reward was known at once: some decision must differ
        for d in log:
            d.known_before = (True,) * len(d.known_before)
    _, bad = core_check(result)
    assert bad


def test_read_back_reports_a_history_that_differs_from_what_was_sent(inprocess) -> None:
    async def go(client: StrideClient):
        result = await replay_cell(client, SHORT, n_players=2, seed=3)
        key = await client.create_key(result.experiment_id)
        dec = result.logs[1][9]
        # someone else overwrites a stored reward: the history no longer equals what was sent
        await client.request("POST", "/players/1/rewards", op="tamper", key=key, expect=(200,),
                             json={"decision_id": dec.decision_id, "steps": dec.steps + 1, "replace": True})
        return await read_back(client, result, key)

    problems = inprocess(go)
    assert len(problems) == 1 and "player 1 day 10" in problems[0] and "steps" in problems[0]
    err = ReplayCheckError("x", problems)
    assert "1 difference" in str(err) and "player 1 day 10" in str(err)


def test_core_check_compares_the_distribution_and_reason_under_faults(inprocess) -> None:
    """With a floor and faults the recomputation holds; a logged distribution or reason that differs
    from the core's (the arm and propensity unchanged) is a mismatch."""
    floored = Cell("ucbt_f0.05", UCBT.simulator, BanditConfig.model_validate(
        {**UCBT.config.model_dump(), "min_propensity": 0.05}))

    async def go(client: StrideClient):
        return await replay_cell(client, floored, n_players=2, seed=5, faults=Faults(late=0.3, drop=0.1, skip=0.1))

    result = inprocess(go)
    total, bad = core_check(result)
    assert total == result.decisions and bad == []
    assert {d.reason for log in result.logs for d in log} >= {"forced", "exploit", "floor"}
    d = result.logs[0][20]
    p = list(d.probabilities)
    other = (d.arm + 1) % len(p)
    p[other] = float(np.nextafter(p[other], 0.0))
    d.probabilities = tuple(p)
    result.logs[1][25].reason = "sample"
    _, bad = core_check(result)
    assert len(bad) == 2 and "probabilities" in bad[0]
