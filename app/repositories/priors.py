"""Prior snapshots (immutable: inserted once, never updated) and the rows a prior is computed from."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from sqlalchemy import Connection, Table, Text, bindparam, func, literal_column, select
from sqlalchemy import cast as sql_cast

from app.db.models import Decision, Player, PriorSnapshot
from app.db.prepared import Prepared
from app.repositories._util import BACKENDS, insert_ignoring_conflicts, utc

__all__ = [
    "Chunk",
    "SnapshotRow",
    "by_period",
    "contexts",
    "get",
    "history_chunks",
    "insert",
    "latest_id",
    "list_page",
    "player_ids",
]

_snap = cast(Table, PriorSnapshot.__table__)
_dec = cast(Table, Decision.__table__)
_pl = cast(Table, Player.__table__)


@dataclass(frozen=True)
class SnapshotRow:
    id: int
    experiment_id: int
    config_version: int
    period: str
    cutoff: dt.datetime
    params: str | None  # the core's Prior.to_json() text; None: too few data to fit a prior
    players: int
    observations: int
    created_at: dt.datetime


_COLUMNS = (
    _snap.c.id,
    _snap.c.experiment_id,
    _snap.c.config_version,
    _snap.c.period,
    _snap.c.cutoff,
    _snap.c.params,
    _snap.c.players,
    _snap.c.observations,
    _snap.c.created_at,
)


def _row(r: Any) -> SnapshotRow:
    return SnapshotRow(
        int(r.id),
        int(r.experiment_id),
        int(r.config_version),
        r.period,
        utc(r.cutoff),
        r.params,
        int(r.players),
        int(r.observations),
        utc(r.created_at),
    )


def insert(
    session: Connection,
    *,
    experiment_id: int,
    config_version: int,
    period: str,
    cutoff: dt.datetime,
    params: str | None,
    players: int,
    observations: int,
    now: dt.datetime,
) -> int | None:
    """Insert the period's snapshot unless one exists (``ON CONFLICT DO NOTHING`` on the UNIQUE
    (experiment, version, period)): its id, or None when another writer's snapshot won."""
    stmt = (
        insert_ignoring_conflicts(session, _snap)
        .values(
            experiment_id=experiment_id,
            config_version=config_version,
            period=period,
            cutoff=cutoff,
            params=params,
            players=players,
            observations=observations,
            created_at=now,
        )
        .returning(_snap.c.id)
    )
    value = session.execute(stmt).scalar()
    return None if value is None else int(value)


def by_period(session: Connection, experiment_id: int, config_version: int, period: str) -> SnapshotRow | None:
    row = session.execute(
        select(*_COLUMNS).where(
            (_snap.c.experiment_id == experiment_id)
            & (_snap.c.config_version == config_version)
            & (_snap.c.period == period)
        )
    ).first()
    return _row(row) if row else None


def get(session: Connection, snapshot_id: int) -> SnapshotRow | None:
    row = session.execute(select(*_COLUMNS).where(_snap.c.id == snapshot_id)).first()
    return _row(row) if row else None


# The latest snapshot of an experiment's version: one lookup on ix_prior_snapshots_latest.
_LATEST = Prepared(
    select(func.max(_snap.c.id)).where(
        (_snap.c.experiment_id == bindparam("experiment_id"))
        & (_snap.c.config_version == bindparam("config_version"))
    )
)


def latest_id(session: Connection, experiment_id: int, config_version: int) -> int | None:
    rows = _LATEST.rows(session, {"experiment_id": experiment_id, "config_version": config_version})
    return None if rows[0][0] is None else int(rows[0][0])


def list_page(
    session: Connection, experiment_id: int, version: int | None, limit: int, offset: int
) -> tuple[list[SnapshotRow], int]:
    """The experiment's snapshots newest first (of one version if given), and how many there are."""
    where = _snap.c.experiment_id == experiment_id
    if version is not None:
        where = where & (_snap.c.config_version == version)
    rows = session.execute(
        select(*_COLUMNS).where(where).order_by(_snap.c.id.desc()).limit(limit).offset(offset)
    ).all()
    total = session.execute(select(func.count()).select_from(_snap).where(where)).scalar_one()
    return [_row(r) for r in rows], int(total)


def player_ids(session: Connection, experiment_id: int) -> list[int]:
    """The experiment's players' ids in ascending order (the order their histories are folded in)."""
    rows = session.execute(
        select(_pl.c.id).where(_pl.c.experiment_id == experiment_id).order_by(_pl.c.id)
    ).all()
    return [int(r[0]) for r in rows]


def _history_query(backend: str) -> Any:
    """The chunk's rewarded decisions as four comma-separated lists (player_id, day, arm_index,
    steps), one aggregate each over the same rows: the database builds the text and numpy parses
    it, far cheaper than a Python tuple per row. The lists are in one (any) order, the same for
    all four (one aggregation pass)."""
    cutoff = bindparam("cutoff", type_=_dec.c.created_at.type)
    rows = (
        select(
            _dec.c.player_id.label("p"), _dec.c.day.label("d"), _dec.c.arm_index.label("a"), _dec.c.steps.label("s")
        )
        .where(
            (_dec.c.player_id >= bindparam("lo"))
            & (_dec.c.player_id <= bindparam("hi"))
            & _dec.c.steps.is_not(None)
            & (_dec.c.rewarded_at <= cutoff)
            & (_dec.c.created_at <= cutoff)
        )
        .subquery()
    )
    if backend == "sqlite":
        lists = [func.group_concat(rows.c[k]) for k in "pdas"]
    else:
        lists = [func.string_agg(sql_cast(rows.c[k], Text), literal_column("','")) for k in "pdas"]
    return select(*lists)


_HISTORY = {name: Prepared(_history_query(name)) for name in BACKENDS}


def contexts(session: Connection, lo: int, hi: int, cutoff: dt.datetime) -> list[tuple[int, int, str]]:
    """(player_id, day, context JSON text) of the decisions ``history_chunks`` reads for the player
    id range [lo, hi] that have a stored context (an experiment with context features)."""
    rows = session.execute(
        select(_dec.c.player_id, _dec.c.day, _dec.c.context).where(
            (_dec.c.player_id >= lo) & (_dec.c.player_id <= hi) & _dec.c.steps.is_not(None)
            & (_dec.c.rewarded_at <= cutoff) & (_dec.c.created_at <= cutoff) & _dec.c.context.is_not(None)
        )
    ).all()
    return [(int(r[0]), int(r[1]), str(r[2])) for r in rows]

# Columns of a chunk's rewarded decisions: player_id, day (1-based), arm_index, steps.
Chunk = tuple[npt.NDArray[np.int64], ...]


def history_chunks(
    session: Connection, ids: Sequence[int], cutoff: dt.datetime, players_per_chunk: int
) -> Iterator[tuple[Sequence[int], Chunk | None]]:
    """Per chunk of ``players_per_chunk`` consecutive players of ``ids`` (ascending, all of one
    experiment): the chunk's ids and its decisions made and rewarded up to ``cutoff``
    (``rewarded_at <= cutoff``) as four int64 columns (player_id, day, arm_index, steps) in an
    unspecified row order (None: none). Decisions without a reward by then are not read: in the
    core's fold an unobserved day leaves the state as it is.

    Players' ids are unique across experiments, so a range of ids [lo, hi] taken from one
    experiment's ascending ids may also hold other experiments' players: those rows are dropped
    here (the id range keeps the statement one index range scan of (player_id, day)).
    """
    stmt = _HISTORY.get(session.dialect.name)
    if stmt is None:
        raise NotImplementedError(f"unsupported database backend {session.dialect.name!r}")
    for start in range(0, len(ids), players_per_chunk):
        chunk = ids[start : start + players_per_chunk]
        lo, hi = chunk[0], chunk[-1]
        texts = stmt.rows(session, {"lo": lo, "hi": hi, "cutoff": cutoff})[0]
        if texts[0] is None:
            yield chunk, None
            continue
        cols = tuple(np.fromstring(t, dtype=np.int64, sep=",") for t in texts)
        if hi - lo + 1 != len(chunk):  # other experiments' players interleave: keep only ours
            mine = np.isin(cols[0], np.asarray(chunk, dtype=np.int64))
            cols = tuple(c[mine] for c in cols)
            if not cols[0].size:
                yield chunk, None
                continue
        yield chunk, cols
