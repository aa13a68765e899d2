"""app.db: hot statements on the DBAPI cursor read and write what Core does; the SQLite WAL checkpointer."""

from __future__ import annotations

import datetime as dt
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import Connection, select
from sqlalchemy.exc import IntegrityError

from app.db import Database
from app.db.prepared import Prepared
from app.repositories import players as repo
from app.repositories._util import insert_ignoring_conflicts, utc
from app.repositories.players import DecisionRow, _dec, _pl
from tests.service.conftest import make_settings

NOW = dt.datetime(2025, 3, 4, 5, 6, 7, 891011, tzinfo=dt.UTC)


def _experiment(conn: Connection) -> int:
    conn.exec_driver_sql(
        "INSERT INTO experiments (name, current_version, created_at, updated_at) "
        "VALUES ('e', 1, '2025-01-01 00:00:00', '2025-01-01 00:00:00')"
    )
    return int(conn.exec_driver_sql("SELECT id FROM experiments").scalar_one())


def _row(pid: int, day: int, **kw: object) -> DecisionRow:
    values: dict[str, object] = dict(
        id=f"dec_{pid}_{day}", player_id=pid, day=day, date=dt.date(2025, 1, day), arm_index=day % 3,
        propensity=1 / 3, forced=day == 1, config_version=1, steps=None, created_at=NOW, rewarded_at=None,
    )
    values.update(kw)
    return DecisionRow(**values)  # type: ignore[arg-type]


@pytest.fixture
def db(db_url: str, tmp_path: Path) -> Iterator[Database]:
    database = Database(db_url, make_settings(db_url, tmp_path))
    yield database
    database.dispose()


def test_written_rows_read_back_through_core_and_prepared_alike(db: Database) -> None:
    with db.transaction() as conn:
        eid = _experiment(conn)
        pid = repo.insert_player(conn, eid, "p", NOW)
        for day in (1, 2, 3):
            assert repo.insert_decision(conn, _row(pid, day))
        assert not repo.insert_decision(conn, _row(pid, 3, id="dup_day"))  # conflict: no row, no error
        assert not repo.insert_decision(conn, _row(pid, 4, id="dup_date", date=dt.date(2025, 1, 2)))
        assert repo.set_steps_if_unset(conn, eid, "p", "dec_1_2", 4321, NOW)
        assert not repo.set_steps_if_unset(conn, eid, "p", "dec_1_2", 99, NOW)  # already set
        assert not repo.set_steps_if_unset(conn, eid + 1, "p", "dec_1_3", 99, NOW)  # other experiment
    with db.transaction(write=False) as conn:
        core = conn.execute(select(*repo._DECISION_COLUMNS).order_by(_dec.c.day)).all()
        assert [r.id for r in core] == ["dec_1_1", "dec_1_2", "dec_1_3"]
        assert [r.date for r in core] == [dt.date(2025, 1, d) for d in (1, 2, 3)]
        assert [r.steps for r in core] == [None, 4321, None]
        assert utc(core[1].rewarded_at) == NOW
        assert utc(core[0].created_at) == NOW
        # the stored text/values are what Core itself writes: a Core insert of the same row compares equal
        hot_pid, log = repo.player_log(conn, eid, "p")
        assert hot_pid == pid
        assert log == [
            repo.LogRow(1, dt.date(2025, 1, 1), 1, None),
            repo.LogRow(2, dt.date(2025, 1, 2), 2, 4321),
            repo.LogRow(3, dt.date(2025, 1, 3), 0, None),
        ]
        assert repo.player_log(conn, eid, "nobody") == (None, [])
        # columns as the bandit folds them; dates converted only when read, slices as lists
        assert list(log.arms) == [1, 2, 0] and list(log.steps) == [None, 4321, None]
        assert log.date(-1) == dt.date(2025, 1, 3) and log[1:] == list(log)[1:] and len(log) == 3


def test_prepared_and_core_store_identical_values(db: Database) -> None:
    """One row written by Core, one by Prepared: the raw stored values are the same."""
    dist = {"probabilities": (0.1 + 0.2, 1 / 3, 1 - (0.1 + 0.2) - 1 / 3), "reason": "exploit"}
    with db.transaction() as conn:
        eid = _experiment(conn)
        pid = repo.insert_player(conn, eid, "p", NOW)
        core_row = _row(pid, 1, id="core", **dist)
        conn.execute(insert_ignoring_conflicts(conn, _dec).values(**core_row.__dict__))
        assert repo.insert_decision(
            conn, _row(pid, 2, id="hot", date=core_row.date + dt.timedelta(days=1), **dist)
        )
        raw = conn.exec_driver_sql(
            "SELECT id, date, created_at, propensity, forced, probabilities, reason FROM decisions ORDER BY day"
        ).all()
    (c_id, c_date, c_created, c_prop, c_forced, c_dist, c_reason) = raw[0]
    (h_id, h_date, h_created, h_prop, h_forced, h_dist, h_reason) = raw[1]
    assert c_dist == h_dist and type(c_dist) is type(h_dist) and c_reason == h_reason == "exploit"
    assert (c_id, h_id) == ("core", "hot")
    assert type(c_date) is type(h_date) and type(c_created) is type(h_created)
    if isinstance(c_date, str):  # SQLite keeps ISO text: same format from both paths
        assert (c_date, h_date) == ("2025-01-01", "2025-01-02")
        assert c_created == h_created
    else:
        assert h_date == c_date + dt.timedelta(days=1) and h_created == c_created
    assert c_prop == h_prop
    assert bool(h_forced) is False and bool(c_forced) is True


def test_driver_errors_surface_as_sqlalchemy_errors(db: Database) -> None:
    """A constraint violation on the cursor is SQLAlchemy's IntegrityError, as Core raises it."""
    plain_insert = Prepared(_dec.insert(), column_keys=_dec.c.keys())
    with pytest.raises(IntegrityError), db.transaction() as conn:
        eid = _experiment(conn)
        pid = repo.insert_player(conn, eid, "p", NOW)
        row = _row(pid, 1)
        plain_insert.rowcount(conn, row.__dict__)
        plain_insert.rowcount(conn, row.__dict__)  # same primary key
    with db.transaction(write=False) as conn:  # and the transaction was rolled back
        assert conn.execute(select(_pl.c.id)).all() == []


def test_sqlite_wal_is_checkpointed_by_the_background_thread(tmp_path: Path) -> None:
    """With STRIDE_SQLITE_CHECKPOINT_S the connections do not checkpoint inside a COMMIT; the
    thread does, so the WAL stops growing and its pages reach the database file."""
    url = f"sqlite:///{tmp_path / 'c.db'}"
    from app.db.migrate import upgrade_head

    upgrade_head(url)
    database = Database(url, make_settings(url, tmp_path, sqlite_checkpoint_s=0.05))
    try:
        with database.transaction() as conn:
            assert conn.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar_one() == 0
            eid = _experiment(conn)
            pid = repo.insert_player(conn, eid, "p", NOW)
            for day in range(1, 29):
                assert repo.insert_decision(conn, _row(pid, day))
        checkpointer = database._checkpointer
        assert checkpointer is not None
        deadline = dt.datetime.now() + dt.timedelta(seconds=10)
        start = checkpointer.checkpoints
        while checkpointer.checkpoints < start + 2 and dt.datetime.now() < deadline:
            threading.Event().wait(0.02)
        assert checkpointer.checkpoints >= start + 2
        # everything is in the main file now: a checkpoint has nothing left to copy
        with database.transaction(write=False) as conn:
            busy, wal_pages, copied = conn.exec_driver_sql("PRAGMA wal_checkpoint(PASSIVE)").one()
            assert busy == 0 and wal_pages == copied
    finally:
        database.dispose()
    assert not checkpointer._thread.is_alive()


def test_sqlite_automatic_checkpoints_when_the_thread_is_off(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'c.db'}"
    database = Database(url, make_settings(url, tmp_path, sqlite_checkpoint_s=0))
    try:
        assert database._checkpointer is None
        with database.transaction() as conn:
            assert conn.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar_one() == 1000
    finally:
        database.dispose()
