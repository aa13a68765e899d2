"""The SQLite durability setting. STRIDE_SQLITE_SYNCHRONOUS=NORMAL (default) or FULL is
applied to every connection of the app's engine, in WAL mode; anything else is refused at start-up.
(What each mode survives is in docs/reliability.md; the crash replay shows NORMAL survives SIGKILL.)"""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import text

from app.main import create_app
from app.settings import Settings
from sim.harness.api import ADMIN_KEY, egreedy_experiment
from sim.harness.backends import sqlite_backend

LEVEL = {"NORMAL": 1, "FULL": 2}


@pytest.mark.parametrize("mode", ["NORMAL", "FULL"])
def test_synchronous_mode_is_applied_to_every_connection(mode: str, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    backend = sqlite_backend(tmp_path)
    monkeypatch.setenv("STRIDE_SQLITE_SYNCHRONOUS", mode)
    settings = Settings(database_url=backend.url, admin_key=ADMIN_KEY, data_dir=tmp_path / "data")
    assert settings.sqlite_synchronous == mode
    app = create_app(settings)
    with TestClient(app) as client:
        # Work through the app first, so that its pooled connections exist.
        r = client.post("/experiments", json=egreedy_experiment(f"dur-{mode}"),
                        headers={"Authorization": f"Bearer {ADMIN_KEY}"})
        assert r.status_code == 201, r.text
        engine = app.state.db.engine
        conns = [engine.connect() for _ in range(3)]  # the pooled one(s) and new ones
        try:
            for conn in conns:
                assert conn.execute(text("PRAGMA synchronous")).scalar_one() == LEVEL[mode]
                assert conn.execute(text("PRAGMA journal_mode")).scalar_one() == "wal"
        finally:
            for conn in conns:
                conn.close()


def test_other_synchronous_values_are_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    for bad in ("OFF", "EXTRA", "0", "normal; DROP TABLE decisions"):
        monkeypatch.setenv("STRIDE_SQLITE_SYNCHRONOUS", bad)
        with pytest.raises(ValidationError):
            Settings()
