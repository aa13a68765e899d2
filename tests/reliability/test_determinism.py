"""The same seeded replay twice, and on the other database, gives identical decision sequences
(player, date, day, arm, propensity), for a randomised and a deterministic strategy: twice on
SQLite, once on PostgreSQL."""

from __future__ import annotations

import pytest

from sim.harness.backends import postgres_backend, sqlite_backend
from sim.harness.crash import seeded_sequences
from sim.harness.postgres import unavailable

PLAYERS, DAYS, SEED = 6, 10, 20260101
STRATEGIES = ("egreedy", "ucbt")


def _run(kind: str, tmp_path_factory: pytest.TempPathFactory, tag: str) -> dict:
    if kind == "sqlite":
        backend = sqlite_backend(tmp_path_factory.mktemp(f"det{tag}"))
    else:
        backend = postgres_backend(f"rel_det{tag}")
    try:
        return seeded_sequences(backend.url, tmp_path_factory.mktemp(f"detlog{tag}"), players=PLAYERS, days=DAYS,
                                seed=SEED, strategies=STRATEGIES, tag=tag)
    finally:
        backend.close()


@pytest.mark.slow
def test_same_seed_same_decisions_twice_and_on_both_databases(tmp_path_factory: pytest.TempPathFactory) -> None:
    runs = {"sqlite-1": _run("sqlite", tmp_path_factory, "s1"), "sqlite-2": _run("sqlite", tmp_path_factory, "s2")}
    reason = unavailable()
    if reason is None:
        runs["postgres"] = _run("postgres", tmp_path_factory, "p1")
    reference = runs["sqlite-1"]
    for name in STRATEGIES:
        assert len(reference[name]) == PLAYERS * DAYS
        # The sequence is not trivial: several arms are chosen, and egreedy explores at random.
        assert len({row[3] for row in reference[name]}) >= 2
    for label, run in runs.items():
        for name in STRATEGIES:
            assert run[name] == reference[name], f"{label} {name} differs from sqlite-1"
    # Two strategies give different sequences: the comparison above is not vacuous.
    assert reference["egreedy"] != reference["ucbt"]
    if reason is not None:
        pytest.skip(f"SQLite runs agree; PostgreSQL part skipped: {reason}")
