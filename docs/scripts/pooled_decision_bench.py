"""One player's decision with and without a population prior, same process.

``python docs/scripts/pooled_decision_bench.py [--calls 400] [--rounds 7] [--days 5 70]``

For each strategy/oracle pair and history length it times the service's decision path
(``app.services.players.compute_decision``) unpooled and pooled (the same config with
``pooling``, deciding with the prior fitted from 2,000 synthetic players, as the snapshot cache
hands it over: a one-row ``PriorBatch``), call after call in alternation so machine noise hits
both alike, and prints the medians of the per-round thread CPU time per call and their ratio.
It also times the snapshot lookup next-arm adds (``PriorCache.latest``: one indexed ``max(id)``
query and a cache hit) on a SQLite file with one snapshot.
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.bandit.pooling import as_batch, fit_prior
from app.db import Database
from app.db.migrate import upgrade_head
from app.repositories.players import LogRow, PlayerLog
from app.services import priors as priors_service
from app.services.experiments import compile_version
from app.services.players import compute_decision
from app.settings import Settings

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]
LEVELS: dict[str, Any] = {"kind": "empirical_bayes"}
# sim pooled's reg-indicator-l1 cells: one lag, indicator arm effects relative to C, a small ridge
REG_INDICATOR: dict[str, Any] = {"kind": "regression", "lags": 1, "arm_effects": "indicator", "ridge": 1e-3,
                                 "reference_arm": 2}
# sim pooled's reg-resid cells: indicator effects relative to C, padding "skip", the same ridge
REG_RESID: dict[str, Any] = {**REG_INDICATOR, "padding": "skip"}
# (strategy, oracle, pooling, forced pulls): the personalizing cells of `sim pooled` last.
PAIRS: list[tuple[dict[str, Any], dict[str, Any], dict[str, Any], int]] = [
    ({"kind": "thompson"}, {"kind": "mean"}, LEVELS, 1),
    ({"kind": "ucbt"}, {"kind": "mean"}, LEVELS, 1),
    ({"kind": "egreedy", "epsilon": 0.11}, {"kind": "regression", "lags": 7}, LEVELS, 1),
    ({"kind": "thompson"}, {"kind": "regression", "lags": 7}, LEVELS, 1),
    ({"kind": "kg"}, {"kind": "mean"}, {"kind": "empirical_bayes", "model": "arms"}, 0),
    ({"kind": "kg"}, {"kind": "mean"}, {"kind": "empirical_bayes", "model": "effects"}, 0),
    ({"kind": "ucbt"}, {"kind": "mean"}, {"kind": "empirical_bayes", "model": "arms"}, 0),
    ({"kind": "kg"}, REG_INDICATOR, {"kind": "empirical_bayes", "coefficients": "identified", "min_players": 100}, 0),
    ({"kind": "kg"}, REG_INDICATOR, {"kind": "empirical_bayes", "coefficients": "every", "min_players": 100}, 0),
    ({"kind": "egreedy", "epsilon": 0.0}, {**REG_RESID, "lags": 7},
     {"kind": "empirical_bayes", "coefficients": "residuals", "min_players": 100}, 0),
    ({"kind": "kg", "pulls": 16, "pilot_day": 8}, {**REG_RESID, "lags": 7},
     {"kind": "empirical_bayes", "coefficients": "residuals", "min_players": 100}, 0),
]


def _log(days: int, seed: int) -> PlayerLog:
    rng = np.random.default_rng(seed)
    start = dt.date(2026, 1, 1)
    return PlayerLog.of(
        LogRow(d + 1, start + dt.timedelta(days=d), int(rng.integers(3)),
               None if d % 9 == 8 else int(rng.normal(5000, 900)))
        for d in range(days)
    )


def _population(compiled: Any, players: int, days: int) -> Any:
    rng = np.random.default_rng(7)
    arms = rng.integers(0, 3, size=(players, days))
    rewards = np.maximum(0, rng.normal(5000, 900, size=(players, 1)) + 300 * arms + rng.normal(0, 700, (players, days)))
    return fit_prior(compiled.policy.config, compiled.policy.fold(arms, rewards.round(), np.ones_like(arms, bool)))


def _time(fn: Any, calls: int) -> float:
    t0 = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - t0) / calls


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--calls", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--days", type=int, nargs="+", default=[5, 70])
    parser.add_argument("--models", nargs="+", default=["levels", "arms", "effects", "reg-identified", "reg-every",
                                                        "reg-residuals"],
                        help="only the pairs pooling with these models")
    args = parser.parse_args()
    print(f"{'strategy/oracle/model':28} {'days':>4} {'unpooled us':>12} {'pooled us':>10} {'ratio':>6}")
    for strategy, oracle, pooling, forced in PAIRS:
        model = pooling.get("model", f"reg-{pooling['coefficients']}" if "coefficients" in pooling else "levels")
        if model not in args.models:
            continue
        base = {"arms": ARMS, "strategy": strategy, "oracle": oracle, "forced_pulls": forced, "seed": 3}
        plain = compile_version(1, 1, base)
        pooled = compile_version(1, 1, {**base, "pooling": pooling})
        prior = _population(pooled, 2000, 30)
        assert prior is not None
        batch = as_batch(pooled.policy.config, prior)
        for days in args.days:
            log = _log(days, days)
            off, on = [], []
            for _ in range(args.rounds):
                off.append(_time(lambda c=plain, lg=log: compute_decision(c, "p-1", lg), args.calls))
                on.append(_time(lambda c=pooled, lg=log, b=batch: compute_decision(c, "p-1", lg, b), args.calls))
            a, b = statistics.median(off) * 1e6, statistics.median(on) * 1e6
            label = f"{strategy['kind']}/{oracle['kind']}/{model}"
            print(f"{label:28} {days:>4} {a:12.1f} {b:10.1f} {b / a:6.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        upgrade_head(url)
        db = Database(url, Settings(database_url=url, experiments_file=None, sqlite_checkpoint_s=0))
        now = dt.datetime.now(dt.UTC)
        try:
            with db.transaction() as s:
                from app.schemas.experiments import ExperimentCreate
                from app.services.audit import CLI, Actor
                from app.services.experiments import create_experiment

                body = {"name": "b", "arms": ARMS, "strategy": {"kind": "thompson"}, "pooling": {"kind": "empirical_bayes"}}
                create_experiment(s, ExperimentCreate.model_validate(body), now, Actor(CLI, "admin"))
            compiled = compile_version(1, 1, {"arms": ARMS, "strategy": {"kind": "thompson"},
                                             "pooling": {"kind": "empirical_bayes"}})
            priors_service.refresh(db, _Versions(compiled), 1, now)
            cache = priors_service.PriorCache()
            with db.transaction(write=False) as s:
                cache.latest(s, compiled)
                lookups = [_time(lambda: cache.latest(s, compiled), args.calls) for _ in range(args.rounds)]
            print(f"snapshot lookup + cache hit (SQLite): {statistics.median(lookups) * 1e6:.1f} us CPU per decision")
        finally:
            db.dispose()


class _Versions:
    """A version cache holding one compiled version."""

    def __init__(self, compiled: Any) -> None:
        self.compiled = compiled

    def get(self, *_: Any) -> Any:
        return self.compiled


if __name__ == "__main__":
    main()
