"""Service == core, decision by decision, and a full 70-day scenario per strategy.

The reference runs the core as the vectorized simulation engine does: a batch of runs named
"0", "1", ... (plus a non-numeric id), keys from ``player_keys(seed, ids)``, one ``decide`` per
day for the whole batch, and ``update`` with the rewards as posted (missing ones unobserved). The
service must answer the same arm and propensity for every player on every day.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

import numpy as np
import pytest

from app.bandit import REASONS, BanditConfig, Policy, player_keys
from tests.service.conftest import PAPER_ARMS, Api

DAYS = 70
PLAYERS = ["0", "1", "17", "walker-9"]
COMBOS = [  # (strategy, oracle, min_propensity)
    ({"kind": "egreedy", "epsilon": 0.11}, {"kind": "mean"}, 0.0),
    ({"kind": "edecr", "epsilon": 0.7}, {"kind": "mean"}, 0.0),
    ({"kind": "ucb1", "c": 2500}, {"kind": "mean"}, 0.0),
    ({"kind": "ucbt"}, {"kind": "mean"}, 0.0),
    ({"kind": "egreedy", "epsilon": 0.11}, {"kind": "regression", "lags": 7}, 0.0),
    ({"kind": "edecr", "epsilon": 0.7}, {"kind": "regression", "lags": 7}, 0.0),
    ({"kind": "ucbt"}, {"kind": "mean"}, 0.05),
    ({"kind": "edecr", "epsilon": 0.7}, {"kind": "regression", "lags": 7}, 0.1),
    ({"kind": "thompson"}, {"kind": "mean"}, 0.0),
    ({"kind": "thompson"}, {"kind": "regression", "lags": 7}, 0.05),
]
START = dt.date(2024, 3, 1)
EFFECT = np.array([-1500.0, 0.0, 1500.0])  # arm C is best by a wide margin


def steps_for(player: int, day: int, arm: int) -> int:
    rng = np.random.default_rng([player, day])
    return int(max(0, round(6000 + EFFECT[arm] + rng.normal(0, 700))))


def missing(player: int, day: int) -> bool:
    """About one reward in eight never arrives (never in the first days, to vary the forced phase)."""
    return day > 2 and np.random.default_rng([player, day, 99]).random() < 0.125


# Every combination on SQLite; on PostgreSQL four of them: an index, a randomised and a sampling
# strategy, both oracles, floored and not (the database stores what the service decides, it does
# not change how it decides).
ON_POSTGRES = (3, 4, 7, 9)


def _case(db: str, combo: tuple[dict[str, Any], dict[str, Any], float]) -> Any:
    strategy, oracle, floor = combo
    marks = [pytest.mark.postgres] if db == "postgres" else []
    return pytest.param(db, *combo, marks=marks, id=f"{db}-{strategy['kind']}-{oracle['kind']}-f{floor:g}")


PARAMS = [_case("sqlite", c) for c in COMBOS] + [_case("postgres", COMBOS[i]) for i in ON_POSTGRES]


@pytest.mark.slow
@pytest.mark.parametrize(("db_url", "strategy", "oracle", "floor"), PARAMS, indirect=["db_url"])
def test_service_equals_core_over_70_days(
    api: Api, strategy: dict[str, Any], oracle: dict[str, Any], floor: float
) -> None:
    seed = 20240301
    forced = 1 if strategy["kind"] != "egreedy" else 2
    _, key = api.experiment_with_key(
        strategy=strategy, oracle=oracle, seed=seed, forced_pulls=forced, min_propensity=floor
    )

    cfg = BanditConfig(
        arm_values=tuple(a["value"] for a in PAPER_ARMS), strategy=strategy, oracle=oracle, forced_pulls=forced,
        min_propensity=floor,
    )
    policy = Policy(cfg)
    n = len(PLAYERS)
    keys = player_keys(seed, PLAYERS)
    state = policy.init(n)
    pulls = np.zeros((n, 3), dtype=np.int64)
    for t in range(1, DAYS + 1):
        ref = policy.decide(state, t, *policy.draws(keys, t))
        rewards = np.zeros(n)
        observed = np.zeros(n, dtype=bool)
        date = (START + dt.timedelta(days=t - 1)).isoformat()
        for i, pid in enumerate(PLAYERS):
            r = api.next_arm(key, pid, date)
            assert r.status_code == 201, r.text
            got = r.json()
            assert got["day"] == t
            assert (got["arm"]["index"], got["propensity"], got["forced"]) == (
                int(ref.arms[i]), float(ref.propensity[i]), bool(ref.forced[i])
            ), (pid, t)
            assert got["probabilities"] == ref.probabilities[i].tolist(), (pid, t)  # every float exactly
            assert got["reason"] == REASONS[int(ref.reason[i])], (pid, t)
            arm = got["arm"]["index"]
            pulls[i, arm] += 1
            if not missing(i, t):
                rewards[i] = steps_for(i, t, arm)
                observed[i] = True
                assert api.reward(key, pid, got["decision_id"], int(rewards[i])).status_code == 201
        state = policy.update(state, ref.arms, rewards, observed)

    # the 70-day scenario, as the client sees it afterwards
    for i, pid in enumerate(PLAYERS):
        summary = api.c.get(f"/players/{pid}", headers=key).json()
        assert summary["decisions"] == DAYS and summary["latest_day"] == DAYS
        assert [a["pulls"] for a in summary["arms"]] == pulls[i].tolist()
        assert summary["rewarded"] == sum(not missing(i, t) for t in range(1, DAYS + 1))
        hist = api.c.get(f"/players/{pid}/history?limit=100", headers=key).json()
        assert [h["day"] for h in hist["items"]] == list(range(1, DAYS + 1))
        assert all(0.0 < h["propensity"] <= 1.0 for h in hist["items"])
        assert all(min(h["probabilities"]) >= floor and h["probabilities"][h["arm"]["index"]] == h["propensity"]
                   for h in hist["items"])
        flags = [h["forced"] for h in hist["items"]]
        quota = 3 * max(forced, 2 if strategy["kind"] in ("ucbt", "thompson") else 0)
        assert flags == sorted(flags, reverse=True) and sum(flags) >= quota  # forced pulls come first
    # every strategy learns that C is best: it is the most pulled arm over the batch
    assert int(np.argmax(pulls.sum(axis=0))) == 2, pulls


def test_late_rewards_are_used_from_then_on(api: Api) -> None:
    """Rewards posted a few days late (after later decisions) enter the state at the next decision,
    folded in day order: the reference is the core's fold of the log as known at each decision."""
    strategy, oracle = {"kind": "egreedy", "epsilon": 0.11}, {"kind": "regression", "lags": 3}
    seed, pid, delay = 7, "3", 3
    _, key = api.experiment_with_key(strategy=strategy, oracle=oracle, seed=seed)
    policy = Policy(BanditConfig(arm_values=(-0.2, -0.1, 0.0), strategy=strategy, oracle=oracle))
    keys = player_keys(seed, [pid])
    arms: list[int] = []
    steps: list[int | None] = []
    ids: list[str] = []
    for t in range(1, 41):
        a = np.array([arms], dtype=np.int64).reshape(1, -1)
        r = np.array([[0.0 if s is None else float(s) for s in steps]]).reshape(1, -1)
        o = np.array([[s is not None for s in steps]], dtype=bool).reshape(1, -1)
        ref = policy.decide(policy.fold(a, r, o), t, *policy.draws(keys, t))
        got = api.next_arm(key, pid, (START + dt.timedelta(days=t - 1)).isoformat()).json()
        assert (got["arm"]["index"], got["propensity"]) == (int(ref.arms[0]), float(ref.propensity[0])), t
        arms.append(got["arm"]["index"])
        steps.append(None)
        ids.append(got["decision_id"])
        if t > delay:  # the reward of day t - delay arrives now
            j = t - delay - 1
            value = steps_for(3, j + 1, arms[j])
            assert api.reward(key, pid, ids[j], value).status_code == 201
            steps[j] = value
