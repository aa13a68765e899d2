"""Computing a prior: every player's history up to the cut-off folded with the core's
``Policy.fold``, a chunk of players at a time in one read transaction, and the core's
``fit_prior`` over the folded states (``compute_prior``)."""

from __future__ import annotations

import datetime as dt
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.bandit import State
from app.bandit.pooling import fit_prior
from app.db import Database
from app.repositories import priors as repo
from app.services.context import stored_columns
from app.services.errors import ComputationFailed
from app.services.experiments import CompiledVersion

__all__ = ["PLAYERS_PER_CHUNK", "ComputedPrior", "PriorComputer", "compute_prior"]

# Players folded per chunk: the rows of about this many histories are held at once.
PLAYERS_PER_CHUNK = 5000


# --- the computation ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ComputedPrior:
    """``params``: ``Prior.to_json()`` (None: too few data); the players whose histories were
    folded and the rewards (observations) they held."""

    params: str | None
    players: int
    observations: int


PriorComputer = Callable[[CompiledVersion, int, dt.datetime], ComputedPrior]
"""``compute(compiled, experiment_id, cutoff)``: how ``refresh`` computes a prior (default:
``compute_prior`` in the calling thread; the service passes one that runs it in a worker process,
``app.services.workers``)."""


def _concat(compiled: CompiledVersion, states: Sequence[State]) -> State:
    """The chunks' states as one batch (the batch axis is the last one of the oracle's
    ``BATCH_LAST`` entries, the first of the others)."""
    if len(states) == 1:
        return states[0]
    last: frozenset[str] = getattr(compiled.policy.oracle, "BATCH_LAST", frozenset())
    return {key: np.concatenate([s[key] for s in states], axis=-1 if key in last else 0) for key in states[0]}


def _fold_chunk(compiled: CompiledVersion, cols: repo.Chunk,
                contexts: Sequence[tuple[int, int, str]] = ()) -> tuple[State, int, int]:
    """The states of a chunk's players (those with a reward, ascending id) from the columns of
    their rewarded decisions (player_id, day, arm_index, steps), each placed at its player's
    row and day; the days between are unobserved, which the fold passes over unchanged, so the
    state is the player's next-arm state at the cut-off. With the chunk's players and rewards.
    ``contexts``: the stored contexts of the chunk's decisions (player_id, day, JSON text), for a
    version with context features: each observation's columns as next-arm encodes them (none
    stored: every feature missing; what the version's features do not accept: missing)."""
    player_ids, days, arm_index, steps = cols
    uniq, player = np.unique(player_ids, return_inverse=True)
    n = int(player.max()) + 1
    horizon = int(days.max())
    day = days - 1
    arms = np.zeros((n, horizon), dtype=np.int64)
    rewards = np.zeros((n, horizon), dtype=np.float64)
    observed = np.zeros((n, horizon), dtype=bool)
    arms[player, day] = arm_index
    observed[player, day] = True
    rewards[player, day] = steps.astype(np.float64)
    policy = compiled.policy
    if not policy.context_columns:
        return policy.fold(arms, rewards, observed), n, int(steps.size)
    ctx = np.tile(np.array(policy.encode_context(None), dtype=np.float64), (n, horizon, 1))
    for pid, d, text in contexts:
        row = int(np.searchsorted(uniq, pid))
        if row < n and uniq[row] == pid and d <= horizon:  # the chunk's players (the id range may hold others)
            ctx[row, d - 1] = stored_columns(policy, text)
    return policy.fold(arms, rewards, observed, ctx), n, int(steps.size)


def _check_finite(text: str) -> None:
    """A prior whose JSON holds NaN or an infinity is a numerical failure, never stored."""

    def refuse(name: str) -> float:
        raise ComputationFailed(f"the fitted prior holds {name}", code="prior_computation_failed")

    def walk(value: Any) -> None:
        if isinstance(value, float) and not math.isfinite(value):
            refuse(repr(value))
        elif isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif isinstance(value, list):
            for v in value:
                walk(v)

    walk(json.loads(text, parse_constant=refuse))


def compute_prior(
    db: Database,
    compiled: CompiledVersion,
    experiment_id: int,
    cutoff: dt.datetime,
    players_per_chunk: int = PLAYERS_PER_CHUNK,
) -> ComputedPrior:
    """Fold every player's history up to ``cutoff`` and fit the prior (blocking: run it off the
    event loop). One read transaction (on PostgreSQL REPEATABLE READ, so every chunk sees the
    same data); database errors propagate as they are (503 at the API), a failure of the
    numbers raises ``ComputationFailed`` (500)."""
    states: list[State] = []
    players = observations = 0
    with db.engine.connect() as conn:
        if not db.is_sqlite:
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        with conn.begin():
            ids = repo.player_ids(conn, experiment_id)
            for chunk, cols in repo.history_chunks(conn, ids, cutoff, players_per_chunk):
                if cols is None:
                    continue
                stored = repo.contexts(conn, chunk[0], chunk[-1], cutoff) if compiled.policy.context_columns else []
                try:
                    state, n, seen = _fold_chunk(compiled, cols, stored)
                except Exception as exc:  # the numbers (or a row the core cannot fold), not the database
                    raise ComputationFailed(
                        f"folding the histories failed: {type(exc).__name__}: {exc}", code="prior_computation_failed"
                    ) from exc
                states.append(state)
                players += n
                observations += seen
    if not states:
        return ComputedPrior(None, 0, 0)
    try:
        prior = fit_prior(compiled.policy.config, _concat(compiled, states))
        text = None if prior is None else prior.to_json()
    except Exception as exc:
        raise ComputationFailed(
            f"fitting the prior failed: {type(exc).__name__}: {exc}", code="prior_computation_failed"
        ) from exc
    if text is None or prior is None:
        return ComputedPrior(None, players, observations)
    _check_finite(text)
    return ComputedPrior(text, prior.players, prior.observations)
