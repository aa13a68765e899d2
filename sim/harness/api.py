"""The reliability runs' server and their small helpers over the live API (real HTTP through the
fixed API contract only)."""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import httpx

from sim.harness.server import ServerProcess

__all__ = [
    "ADMIN_KEY",
    "START_DATE",
    "LiveServer",
    "admin_headers",
    "bearer",
    "create_experiment",
    "egreedy_experiment",
    "history",
    "is_problem",
    "steps_for",
]

ADMIN_KEY = "reladmin_" + secrets.token_hex(20)  # a known key, searched for in dumps and logs
START_DATE = dt.date(2026, 1, 1)


class LiveServer(ServerProcess):
    """The service on an existing database (not migrated here: its start-up migrations decide),
    with ``ADMIN_KEY``, its full log (access log, level info) in ``log_path``, ready when
    ``/healthz`` answers; killable and restartable on the same port and database."""

    def __init__(self, db_url: str, log_path: Path, env: Mapping[str, str] | None = None,
                 port: int | None = None) -> None:
        super().__init__(db_url, admin_key=ADMIN_KEY, migrate=False, data_dir=log_path.parent / "data",
                         log_path=log_path, env=env, port=port, log_level="info", access_log=True,
                         ready_path="/healthz", uvicorn_args=())

    def __enter__(self) -> LiveServer:
        self.start()
        return self


def is_problem(response: httpx.Response) -> bool:
    """An RFC 9457 problem: the media type, and a JSON object with status and a string code."""
    if not response.headers.get("content-type", "").startswith("application/problem+json"):
        return False
    try:
        body = response.json()
    except ValueError:
        return False
    return isinstance(body, dict) and body.get("status") == response.status_code and isinstance(body.get("code"), str)


def egreedy_experiment(name: str, seed: int = 0, n_arms: int = 3, strategy: Mapping[str, Any] | None = None,
                       forced_pulls: int = 1) -> dict[str, Any]:
    return {
        "name": name,
        "arms": [{"name": f"arm{i}", "value": float(1000 * i)} for i in range(n_arms)],
        "strategy": dict(strategy or {"kind": "egreedy", "epsilon": 0.11}),
        "oracle": {"kind": "mean"},
        "forced_pulls": forced_pulls,
        "seed": seed,
        "calendar": "virtual",  # the harness's players start on START_DATE, whatever today is
    }


def admin_headers() -> dict[str, str]:
    return {"Authorization": f"Bearer {ADMIN_KEY}"}


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def create_experiment(client: httpx.Client, body: Mapping[str, Any]) -> tuple[int, str, str]:
    """(experiment id, client key, key id) of a new experiment with one client key."""
    r = client.post("/experiments", json=dict(body), headers=admin_headers())
    assert r.status_code == 201, (r.status_code, r.text)
    exp_id = int(r.json()["id"])
    r = client.post(f"/experiments/{exp_id}/keys", json={}, headers=admin_headers())
    assert r.status_code == 201, (r.status_code, r.text)
    return exp_id, str(r.json()["key"]), str(r.json()["id"])


def history(client: httpx.Client, player: str, key: str, page_size: int = 100) -> list[dict[str, Any]]:
    """Every decision of ``player`` in day order, following the pages."""
    items: list[dict[str, Any]] = []
    after: int | None = None
    for _ in range(10_000):
        params: dict[str, Any] = {"limit": page_size}
        if after is not None:
            params["after_day"] = after
        r = client.get(f"/players/{player}/history", params=params, headers=bearer(key))
        assert r.status_code == 200, (r.status_code, r.text)
        page = r.json()
        items.extend(page["items"])
        after = page.get("next_after_day")
        if after is None:
            return items
    raise AssertionError("history pagination did not end")


def steps_for(seed: int, player: str, day: int) -> int:
    """A deterministic step count of (seed, player, day)."""
    h = hashlib.blake2b(f"{seed}:{player}:{day}".encode(), digest_size=8).digest()
    return 2000 + int.from_bytes(h, "big") % 12000
