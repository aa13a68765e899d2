"""The simulation engine: R runs x h days of every cell, vectorised over runs, a client of the core.

Per chunk of runs (a multiple of ``BLOCK`` ids, so that chunks are unions of whole blocks) the
engine computes once what every cell shares - the decision keys of the runs (run i is the player
named ``str(i)``), both decision uniforms for every day, and each simulator's base-step and
adjustment streams - and then plays every cell on them, looping over days only:

    u_coin, u_pick = decision_uniforms(keys, t)
    u_draw = posterior_uniforms(keys, t, n_arms)  # only for a sampling strategy (Thompson)
    d = policy.decide(state, t, u_coin, u_pick, u_draw, with_probabilities=False)
    rewards = simulator.rewards(steps[t - 1], adjust[t - 1], d.arms)
    state = policy.update(state, d.arms, rewards)

The shared streams and the day loop are in ``sim.days`` (with the day's context for a simulator
that has a context model and a contextual config, sim/context.py). ``run`` asks the core for the arms only; ``trajectories`` also for every decision's
probabilities (the same arms). Statistics are reduced per block of ``BLOCK`` run ids and the block partials are combined with
``math.fsum``, so results are bit-identical whatever the chunk size or the number of workers.

**Cohort mode** (``cohort=C``): runs 0..R-1 are the players of R / C cohorts of C consecutive
run ids that start together. A cell whose config pools (``BanditConfig.pooling``) recomputes
each cohort's prior with ``app.bandit.fit_priors`` from the cohort's states at the end of every
``refresh_days``-th day, exactly as the service's snapshot of that cohort would be, and decides
the next days with it (day 1, before any data, is unpooled). Chunks hold whole cohorts,
statistics are reduced per cohort and standard errors are over the cohorts' means (the players
of a cohort are not independent once they share a prior); unpooled cells in the same run are
reduced the same way, so that pooled and unpooled cells compare on equal terms.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from app.bandit import BanditConfig, Policy
from app.bandit.thompson import warm_quantiles
from sim.days import Shared as _Shared
from sim.days import enrollment_starts
from sim.days import horizon_of as _horizon
from sim.days import play as _play
from sim.days import shared as _shared
from sim.field import Field
from sim.simulators import BLOCK, Simulator

__all__ = ["DEFAULT_CHUNK", "LAST_DAYS", "Cell", "CellResult", "Shared", "Trajectories", "enrollment_starts", "play", "run",
           "shared_streams", "trajectories"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# Runs per chunk: 4 blocks. The regression oracle is faster in batches of this size than in larger
# ones (its arrays stay in cache); the mean-oracle strategies do not care (docs/benchmarks.md).
DEFAULT_CHUNK = 4 * BLOCK
LAST_DAYS = 7
_MOMENTS = 5  # per block: runs, sum and sum of squares of per-run overall means and last-7 means


@dataclass(frozen=True)
class Cell:
    """One experiment: a bandit configuration played against a simulator. ``name`` labels it."""

    name: str
    simulator: Simulator
    config: BanditConfig
    field: Field | None = None  # unavailable arms, undelivered decisions, offline spells (sim.field)


@dataclass(frozen=True)
class CellResult:
    """Aggregates over ``runs`` runs of one cell.

    ``daily``: mean reward by day, shape (h,). ``overall`` / ``last7``: mean over runs of each
    run's average reward over all h days / the last 7 days, with standard errors std/sqrt(runs).
    ``arms``: the chosen arms, shape (runs, h), when asked for.
    """

    cell: Cell
    runs: int
    daily: FloatArray
    overall: float
    overall_se: float
    last7: float
    last7_se: float
    arms: npt.NDArray[np.int8] | None = None
    cohorts: int = 0  # cohort mode: the number of cohorts the SEs are over (0: over runs)


@dataclass(frozen=True)
class Trajectories:
    """Decision-by-decision record of some runs of one cell, shapes (n_runs, h); ``probabilities``
    (n_runs, h, K) every arm's probability at each decision, ``reason`` indices into
    ``app.bandit.REASONS``."""

    arms: IntArray
    rewards: FloatArray
    propensity: FloatArray
    forced: npt.NDArray[np.bool_]
    probabilities: FloatArray
    reason: npt.NDArray[np.int8]
    planned: npt.NDArray[np.bool_] | None = None  # a cell with a Field: the decisions taken from a plan
    available: npt.NDArray[np.bool_] | None = None  # and (n_runs, h, K) the arms available to each


# The engine's shared streams and day loop, for tools that check a re-implementation against it
# bit for bit (docs/scripts/epsilon_readings.py).
Shared = _Shared
shared_streams = _shared
play = _play


def _block_partials(rewards: FloatArray, group: int = BLOCK) -> tuple[FloatArray, FloatArray]:
    """Per-block (or per-cohort: ``group`` runs) sums of a chunk's rewards (h, n): daily sums
    (nb, h) and moments (nb, 5)."""
    h, n = rewards.shape
    overall = rewards.sum(axis=0) / h
    last = rewards[-LAST_DAYS:].sum(axis=0) / LAST_DAYS
    starts = range(0, n, group)
    daily = np.stack([rewards[:, s : s + group].sum(axis=1) for s in starts])
    moments = np.array([
        [min(group, n - s), math.fsum(overall[s : s + group]), math.fsum(overall[s : s + group] ** 2),
         math.fsum(last[s : s + group]), math.fsum(last[s : s + group] ** 2)]
        for s in starts
    ])
    return daily, moments


_ChunkOut = list[tuple[FloatArray, FloatArray, npt.NDArray[np.int8] | None]]


@dataclass(frozen=True)
class _Mode:
    keep_arms: bool = False
    cohort: int | None = None
    refresh_days: int = 1
    enroll_days: int = 1


def _chunk(cells: Sequence[Cell], seed: int, mode: _Mode, first: int, n: int) -> _ChunkOut:
    run_ids = np.arange(first, first + n, dtype=np.int64)
    shared = _shared(cells, seed, run_ids, mode.cohort, mode.refresh_days, mode.enroll_days)
    keep_arms = mode.keep_arms
    h = _horizon(cells)
    out: _ChunkOut = []
    for cell in cells:
        rewards = np.empty((h, n))
        arms = np.empty((h, n), dtype=np.int8) if keep_arms else None
        for t, (d, r) in enumerate(_play(cell, shared)):
            rewards[t] = r
            if arms is not None:
                arms[t] = d.arms
        daily, moments = _block_partials(rewards, mode.cohort or BLOCK)
        out.append((daily, moments, None if arms is None else np.ascontiguousarray(arms.T)))
    return out


_WORKER: tuple[Sequence[Cell], int, _Mode] | None = None


def _worker_init(cells: Sequence[Cell], seed: int, mode: _Mode) -> None:
    global _WORKER
    _WORKER = (cells, seed, mode)


def _worker_chunk(span: tuple[int, int]) -> _ChunkOut:
    assert _WORKER is not None
    return _chunk(*_WORKER, *span)


@contextmanager
def _chunks(
    cells: list[Cell], seed: int, mode: _Mode, spans: list[tuple[int, int]], workers: int, scheduler: str | None
) -> Iterator[Iterator[tuple[int, _ChunkOut]]]:
    """``(i, partials of spans[i])`` for every span, in any order: on the Dask cluster or locally."""
    if scheduler is not None:
        from sim.cluster import dask_chunks

        with dask_chunks(scheduler, _chunk, (cells, seed, mode), spans) as results:
            yield results
    elif workers > 1 and len(spans) > 1:
        # fork: workers inherit the imported modules and the caller needs no __main__ guard. The
        # pool is made before the progress bar so that no thread exists at fork time.
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        pool = mp.get_context(method).Pool(min(workers, len(spans)), _worker_init, (cells, seed, mode))
        try:
            yield enumerate(pool.imap(_worker_chunk, spans))
            pool.close()
            pool.join()
        finally:
            pool.terminate()
    else:
        yield ((i, _chunk(cells, seed, mode, *s)) for i, s in enumerate(spans))


def _mean_se(s1: float, s2: float, n: int) -> tuple[float, float]:
    mean = s1 / n
    var = max(s2 - s1 * mean, 0.0) / (n - 1) if n > 1 else math.nan
    return mean, math.sqrt(var / n)


def run(
    cells: Sequence[Cell],
    seed: int,
    runs: int,
    *,
    workers: int = 1,
    chunk: int | None = None,
    keep_arms: bool = False,
    progress: bool | None = None,
    scheduler: str | None = None,
    cohort: int | None = None,
    refresh_days: int = 1,
    enroll_days: int = 1,
) -> list[CellResult]:
    """Play ``runs`` runs (ids 0..runs-1) of every cell; results in the order of ``cells``.

    ``chunk`` (a multiple of ``BLOCK``, or of ``cohort`` in cohort mode; default
    ``DEFAULT_CHUNK`` rounded down to whole cohorts) bounds memory; ``workers`` local processes
    share the chunks, or the Dask cluster whose scheduler is at ``scheduler`` plays them
    (``sim.cluster``). None of these changes any result. ``progress``: a tqdm bar on stderr
    (None: when stderr is a terminal and there is more than one chunk). ``keep_arms`` keeps
    every chosen arm (runs x h bytes per cell): for small ``runs``. ``cohort``: cohort mode (see
    the module docstring; ``runs`` a multiple of it), the prior refreshed every ``refresh_days``;
    ``enroll_days`` > 1: each cohort enrolls over that many days (``enrollment_starts``), the
    prior refreshed on calendar days from every player with data.
    """
    if runs < 1 or not cells:
        raise ValueError("need at least one run and one cell")
    group = BLOCK if cohort is None else cohort
    if cohort is not None and (cohort < 1 or runs % cohort):
        raise ValueError("cohort mode needs runs a positive multiple of the cohort size")
    if refresh_days < 1:
        raise ValueError("refresh_days must be >= 1")
    if enroll_days < 1 or (enroll_days > 1 and cohort is None):
        raise ValueError("enroll_days must be >= 1, and > 1 only in cohort mode")
    if chunk is None:
        chunk = DEFAULT_CHUNK if cohort is None else max(1, DEFAULT_CHUNK // cohort) * cohort
    if chunk < group or chunk % group:
        name = f"BLOCK = {BLOCK}" if cohort is None else f"the cohort size {cohort}"
        raise ValueError(f"chunk must be a positive multiple of {name}")
    horizon = _horizon(cells)
    if any(Policy(c.config).samples for c in cells):
        warm_quantiles(horizon)  # the t quantile rows of every dof a run meets, built once before forking
    spans = [(first, min(chunk, runs - first)) for first in range(0, runs, chunk)]
    if progress is None:
        progress = len(spans) > 1 and sys.stderr.isatty()
    outs: list[_ChunkOut] = [[] for _ in spans]
    mode = _Mode(keep_arms, cohort, refresh_days, enroll_days)
    with _chunks(list(cells), seed, mode, spans, workers, scheduler) as results, tqdm(
            total=runs, unit="run", unit_scale=True, file=sys.stderr, disable=not progress,
            desc=f"{len(cells)} cells") as bar:
        for i, out in results:
            outs[i] = out
            bar.update(spans[i][1])
    return [_combine(cell, [o[k] for o in outs], runs, cohort) for k, cell in enumerate(cells)]


def _combine(cell: Cell, parts: list[tuple[FloatArray, FloatArray, Any]], runs: int, cohort: int | None = None
             ) -> CellResult:
    daily = np.concatenate([p[0] for p in parts])
    moments = np.concatenate([p[1] for p in parts])
    n = int(moments[:, 0].sum())
    assert n == runs
    if cohort is None:
        col = [math.fsum(moments[:, j]) for j in range(_MOMENTS)]
        overall, overall_se = _mean_se(col[1], col[2], n)
        last7, last7_se = _mean_se(col[3], col[4], n)
    else:  # per-cohort means (whole cohorts of equal size): mean and SE over the cohorts
        g = moments.shape[0]
        means = [moments[:, 1] / cohort, moments[:, 3] / cohort]
        overall, overall_se = _mean_se(math.fsum(means[0]), math.fsum(means[0] ** 2), g)
        last7, last7_se = _mean_se(math.fsum(means[1]), math.fsum(means[1] ** 2), g)
    daily_mean = np.array([math.fsum(daily[:, t]) for t in range(daily.shape[1])]) / n
    arms = np.concatenate([p[2] for p in parts]) if parts[0][2] is not None else None
    return CellResult(cell, n, daily_mean, overall, overall_se, last7, last7_se, arms,
                      0 if cohort is None else moments.shape[0])


def trajectories(cell: Cell, seed: int, run_ids: Sequence[int] | IntArray, cohort: int | None = None,
                 refresh_days: int = 1, enroll_days: int = 1) -> Trajectories:
    """Every decision of the given runs of ``cell``: what ``run`` computes for them, in any batch.

    The replay client compares these decision by decision with what the service decided for the
    players named ``str(i)``. In cohort mode (a pooling cell) the ids, in the given order, are
    the players of consecutive cohorts of ``cohort`` (len(run_ids) a multiple of it).
    """
    ids = np.asarray(run_ids, dtype=np.int64)
    if cohort is not None and (cohort < 1 or ids.size % cohort):
        raise ValueError("the run ids must form whole cohorts")
    if enroll_days > 1 and cohort is None:
        raise ValueError("rolling enrollment needs cohort mode")
    shared = _shared([cell], seed, ids, cohort, refresh_days, enroll_days)
    days = list(_play(cell, shared, with_probabilities=True))
    planned = available = None
    if cell.field is not None:
        assert shared.keys is not None
        fd = cell.field.draws(shared.keys, len(days), cell.config.n_arms)
        planned, available = fd.offline.T.copy(), fd.available.transpose(1, 0, 2).copy()
    return Trajectories(
        arms=np.stack([d.arms for d, _ in days], axis=1),
        rewards=np.stack([r for _, r in days], axis=1),
        propensity=np.stack([d.propensity for d, _ in days], axis=1),
        forced=np.stack([d.forced for d, _ in days], axis=1),
        probabilities=np.stack([d.probabilities for d, _ in days], axis=1),
        reason=np.stack([d.reason for d, _ in days], axis=1),
        planned=planned,
        available=available,
    )
