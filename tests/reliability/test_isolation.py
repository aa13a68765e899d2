"""Isolation of experiments, and keys never stored or logged in plaintext.

Two experiments A and B with their own client keys and data. With A's key, every /players
endpoint is called with every id of B (players, decisions) and with random ids: each answer must be
the same 404 as for an id that does not exist, and no answer may contain anything of B's. Then the
database dump and the server log must not contain any key in plaintext."""

from __future__ import annotations

import datetime as dt
import random
import secrets
import subprocess

import httpx
import pytest

from sim.harness.api import (
    ADMIN_KEY,
    START_DATE,
    LiveServer,
    admin_headers,
    bearer,
    create_experiment,
    egreedy_experiment,
    history,
    is_problem,
)
from sim.harness.backends import Backend


def _play(api: httpx.Client, key: str, player: str, days: int, base_steps: int) -> list[dict]:
    out = []
    for d in range(days):
        date = (START_DATE + dt.timedelta(days=d)).isoformat()
        r = api.post(f"/players/{player}/next-arm", json={"date": date}, headers=bearer(key))
        assert r.status_code == 201, r.text
        dec = r.json()
        r = api.post(f"/players/{player}/rewards", json={"decision_id": dec["decision_id"], "steps": base_steps + d},
                     headers=bearer(key))
        assert r.status_code == 201, r.text
        out.append(dec)
    return out


@pytest.fixture(scope="module")
def world(server: LiveServer) -> dict:
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        a_id, ka, ka_id = create_experiment(api, egreedy_experiment("iso-A", seed=1))
        b_id, kb, kb_id = create_experiment(api, egreedy_experiment("iso-B", seed=2))
        b_players = {p: _play(api, kb, p, 4, 7000) for p in ("bob", "carol", "shared")}
        a_players = {p: _play(api, ka, p, 3, 3000) for p in ("alice", "shared")}
    return {"a": (a_id, ka, ka_id), "b": (b_id, kb, kb_id), "a_players": a_players, "b_players": b_players}


def _secrets_of_b(world: dict) -> list[str]:
    _, kb, _ = world["b"]
    ids = [d["decision_id"] for decs in world["b_players"].values() for d in decs]
    return [kb, *ids, "carol", "bob"]


def _assert_not_found_like_absent(r: httpx.Response, leaks: list[str], path: str) -> None:
    assert r.status_code == 404, (path, r.status_code, r.text)
    assert is_problem(r), (path, r.text)
    sent = str(r.request.url) + r.request.content.decode()
    for s in leaks:
        # What the caller sent may be echoed back (e.g. "no decision 'dec_...'"); nothing else of B's.
        if s in sent:
            continue
        assert s not in r.text, (path, s, r.text)


@pytest.mark.slow
def test_foreign_and_random_ids_answer_404_and_reveal_nothing(api: httpx.Client, world: dict) -> None:
    _, ka, _ = world["a"]
    leaks = _secrets_of_b(world)
    rng = random.Random(5)
    alice_dec = world["a_players"]["alice"][0]["decision_id"]
    foreign_decisions = [d["decision_id"] for decs in world["b_players"].values() for d in decs]
    random_decisions = [f"dec_{secrets.token_hex(16)}" for _ in range(5)] + ["x", "0", "dec_" + "0" * 32]
    random_players = [f"nobody{rng.randrange(10**9)}" for _ in range(5)]
    checked = 0
    codes: dict[str, set[str]] = {}
    for player in ["bob", "carol", *random_players]:
        for method, path in (("GET", f"/players/{player}"), ("GET", f"/players/{player}/history"),
                             ("DELETE", f"/players/{player}")):
            r = api.request(method, path, headers=bearer(ka))
            _assert_not_found_like_absent(r, leaks, path)
            codes.setdefault(f"{method} players/x{path.split(player)[1]}", set()).add(r.json()["code"])
            checked += 1
    # Rewards for B's decisions and random decisions, under B's players, A's players and random ones.
    for player in ["bob", "alice", "shared", *random_players[:2]]:
        for dec in foreign_decisions + random_decisions:
            for steps, replace in ((5, False), (6, True)):
                path = f"/players/{player}/rewards"
                r = api.post(path, json={"decision_id": dec, "steps": steps, "replace": replace}, headers=bearer(ka))
                # A has no such player, or its player has no such decision: 404 either way.
                _assert_not_found_like_absent(r, leaks, path)
                codes.setdefault("POST rewards", set()).add(r.json()["code"])
                checked += 1
    # A's own decision under a player of B's name that A does not have.
    r = api.post("/players/carol/rewards", json={"decision_id": alice_dec, "steps": 1}, headers=bearer(ka))
    _assert_not_found_like_absent(r, leaks, "/players/carol/rewards")
    # The same absent-id answer for a foreign id as for a random one (no existence oracle).
    for k, v in codes.items():
        assert len(v) <= 2, (k, v)
    r_foreign = api.get("/players/bob", headers=bearer(ka)).json()
    r_random = api.get("/players/nobody-at-all", headers=bearer(ka)).json()
    assert r_foreign["code"] == r_random["code"] and r_foreign["title"] == r_random["title"]
    assert checked > 100


def test_same_player_name_in_two_experiments_is_two_players(api: httpx.Client, world: dict) -> None:
    _, ka, _ = world["a"]
    _, kb, _ = world["b"]
    a_hist = history(api, "shared", ka)
    b_hist = history(api, "shared", kb)
    assert [d["decision_id"] for d in a_hist] == [d["decision_id"] for d in world["a_players"]["shared"]]
    assert [d["decision_id"] for d in b_hist] == [d["decision_id"] for d in world["b_players"]["shared"]]
    assert {d["steps"] for d in a_hist} == {3000, 3001, 3002}
    summary = api.get("/players/shared", headers=bearer(ka)).json()
    assert summary["decisions"] == 3 and summary["experiment_id"] == world["a"][0]
    assert not set(_secrets_of_b(world)[1:-2]) & set(str(summary).split("'"))


def test_next_arm_for_foreign_player_name_starts_a_new_player(api: httpx.Client, world: dict) -> None:
    _, ka, _ = world["a"]
    _, kb, _ = world["b"]
    date = (START_DATE + dt.timedelta(days=30)).isoformat()
    r = api.post("/players/carol/next-arm", json={"date": date}, headers=bearer(ka))
    assert r.status_code == 201 and r.json()["day"] == 1  # B's carol has 4 days: not visible here
    assert all(s not in r.text for s in _secrets_of_b(world)[1:-2])
    # B's carol is untouched.
    assert [d["decision_id"] for d in history(api, "carol", kb)] == [
        d["decision_id"] for d in world["b_players"]["carol"]
    ]
    # Erasing A's carol does not touch B's carol.
    assert api.delete("/players/carol", headers=bearer(ka)).status_code == 204
    assert len(history(api, "carol", kb)) == 4


def test_client_keys_cannot_manage_experiments(api: httpx.Client, world: dict) -> None:
    a_id, ka, _ = world["a"]
    b_id, kb, kb_id = world["b"]
    for method, path, body in (
        ("GET", f"/experiments/{b_id}", None),
        ("GET", f"/experiments/{a_id}", None),
        ("PATCH", f"/experiments/{b_id}", {"name": "stolen"}),
        ("POST", f"/experiments/{b_id}/keys", {}),
        ("GET", f"/experiments/{b_id}/keys", None),
        ("DELETE", f"/experiments/{b_id}/keys/{kb_id}", None),
        ("POST", "/experiments", egreedy_experiment("by-client")),
    ):
        r = api.request(method, path, json=body, headers=bearer(ka))
        assert r.status_code in (401, 403, 404), (method, path, r.status_code)
        assert is_problem(r)
        assert kb not in r.text
        assert kb_id not in r.text.replace(path, "")  # the instance echoes the path sent
    # B's key still works after A's attempt to revoke it.
    assert api.get("/players/bob", headers=bearer(kb)).status_code == 200
    # Revoking B's key via A's experiment id answers 404 (not B's key) and leaves it working.
    r = api.delete(f"/experiments/{a_id}/keys/{kb_id}", headers=admin_headers())
    assert r.status_code == 404 and is_problem(r)
    assert api.get("/players/bob", headers=bearer(kb)).status_code == 200


def test_missing_wrong_and_revoked_keys_answer_401(api: httpx.Client, world: dict) -> None:
    _, ka, _ = world["a"]
    a_id = world["a"][0]
    tampered = ka[:-4] + ("AAAA" if not ka.endswith("AAAA") else "BBBB")
    for headers in ({}, {"Authorization": "Bearer"}, {"Authorization": "Bearer nope"},
                    {"Authorization": f"Bearer {tampered}"}, {"Authorization": ka}, {"Authorization": f"Basic {ka}"}):
        r = api.get("/players/alice", headers=headers)
        assert r.status_code == 401, (headers, r.status_code, r.text)
        assert is_problem(r)
        assert ka not in r.text
    # A new key revoked answers 401 at once.
    r = api.post(f"/experiments/{a_id}/keys", json={}, headers=admin_headers())
    new_key, new_id = r.json()["key"], r.json()["id"]
    assert api.get("/players/alice", headers=bearer(new_key)).status_code == 200
    assert api.delete(f"/experiments/{a_id}/keys/{new_id}", headers=admin_headers()).status_code == 204
    r = api.get("/players/alice", headers=bearer(new_key))
    assert r.status_code == 401 and is_problem(r)


def _dump(backend: Backend) -> str:
    if backend.sqlite_path is not None:
        import sqlite3

        conn = sqlite3.connect(str(backend.sqlite_path))
        try:
            text = "\n".join(conn.iterdump())
        finally:
            conn.close()
        # Also the raw bytes of the file and its WAL, in case a page holds an old version.
        raw = b""
        for suffix in ("", "-wal"):
            p = backend.sqlite_path.with_name(backend.sqlite_path.name + suffix)
            if p.exists():
                raw += p.read_bytes()
        return text + raw.decode("latin-1")
    url = backend.url.replace("postgresql+psycopg://", "postgresql://", 1)
    out = subprocess.run(["pg_dump", "--no-owner", url], check=True, capture_output=True, text=True, timeout=120)
    return out.stdout


def test_keys_are_not_in_plaintext_in_the_database_or_the_log(
    api: httpx.Client, world: dict, backend: Backend, server: LiveServer
) -> None:
    _, ka, _ = world["a"]
    _, kb, _ = world["b"]
    # Provoke error paths that might log a key: a wrong key, a revoked one, a 404, a 422.
    api.get("/players/alice", headers=bearer(ka + "x"))
    api.post("/players/alice/rewards", json={"decision_id": "nope", "steps": "many"}, headers=bearer(ka))
    api.get("/players/nobody", headers=bearer(kb))
    dump = _dump(backend)
    assert "api_keys" in dump  # the dump is real: it has the keys table
    log_text = server.log_text()
    for key in (ka, kb, ADMIN_KEY):
        secret = key.split("_", 2)[-1]  # tag_id_secret (client keys) or name_secret (the admin key)
        assert len(secret) >= 16
        assert key not in dump, "a key is stored in plaintext"
        assert secret not in dump, "the secret part of a key is stored in plaintext"
        assert key not in log_text and secret not in log_text, "a key appears in the server log"
