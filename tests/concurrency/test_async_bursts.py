"""Simultaneous calls for one player-day.

64 simultaneous next-arm calls for one player and date, repeated: exactly one decision each time
and every caller gets it. 32 simultaneous rewards for one decision with identical values: one
201, the rest 200; with different values: one stored (201), every other caller 200 (it sent the
winner's value) or 409 reward_conflict; the stored value is the winner's. Zero 5xx throughout."""

from __future__ import annotations

import asyncio
import datetime as dt
import os
import ssl
from collections import Counter

import httpx
import pytest

from sim.harness.api import START_DATE, LiveServer, bearer, create_experiment, egreedy_experiment, history

ROUNDS = int(os.environ.get("STRIDE_RELIABILITY_ROUNDS", "3"))  # the full run repeats more


@pytest.fixture(scope="module")
def key(server: LiveServer) -> str:
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        return create_experiment(api, egreedy_experiment("concurrency"))[1]


class Callers:
    """n clients, each with its own open connection (one pool per caller: httpx's shared pool gets
    slow with many connections), whose requests are released at once by ``burst``."""

    def __init__(self, base: str, key: str, n: int) -> None:
        ctx = ssl.create_default_context()  # one SSL context for all (never used: plain http)
        self.key = key
        self.clients = [httpx.AsyncClient(base_url=base, timeout=60, verify=ctx) for _ in range(n)]

    async def __aenter__(self) -> Callers:
        await asyncio.gather(*(c.get("/healthz") for c in self.clients))  # open the connections
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.gather(*(c.aclose() for c in self.clients))

    async def burst(self, make) -> list[httpx.Response]:
        gate = asyncio.Event()

        async def one(i: int) -> httpx.Response:
            await gate.wait()
            method, path, body = make(i)
            return await self.clients[i].request(method, path, json=body, headers=bearer(self.key))

        tasks = [asyncio.create_task(one(i)) for i in range(len(self.clients))]
        await asyncio.sleep(0.01)
        gate.set()
        return await asyncio.gather(*tasks)


@pytest.mark.slow
def test_64_simultaneous_next_arm_calls_make_one_decision(server: LiveServer, key: str) -> None:
    async def main() -> None:
        async with Callers(server.base_url, key, 64) as callers:
            for rnd in range(ROUNDS):
                player = f"herd{rnd}"
                for day in range(2):  # a new player's first day, and a later day with history
                    date = (START_DATE + dt.timedelta(days=day)).isoformat()
                    rs = await callers.burst(lambda i, p=player, d=date: ("POST", f"/players/{p}/next-arm", {"date": d}))
                    statuses = Counter(r.status_code for r in rs)
                    assert statuses[201] == 1 and statuses[200] == 63, statuses
                    ids = {r.json()["decision_id"] for r in rs}
                    arms = {r.json()["arm"]["index"] for r in rs}
                    assert len(ids) == 1 and len(arms) == 1
                    with httpx.Client(base_url=server.base_url, timeout=30) as api:
                        items = history(api, player, key)
                    assert len(items) == day + 1 and items[-1]["decision_id"] in ids and items[-1]["date"] == date

    asyncio.run(main())


@pytest.mark.slow
def test_32_simultaneous_rewards(server: LiveServer, key: str) -> None:
    async def main(api: httpx.Client) -> None:
        async with Callers(server.base_url, key, 32) as callers:
            for rnd in range(ROUNDS):
                player = f"rew{rnd}"
                decs = [api.post(f"/players/{player}/next-arm",
                                 json={"date": (START_DATE + dt.timedelta(days=d)).isoformat()},
                                 headers=bearer(key)).json()["decision_id"] for d in range(2)]
                # Identical values: one stored, 31 idempotent.
                same = await callers.burst(lambda i, p=player, d=decs[0]: (
                    "POST", f"/players/{p}/rewards", {"decision_id": d, "steps": 4321}))
                st = Counter(r.status_code for r in same)
                assert st == Counter({201: 1, 200: 31}), st
                assert {r.json()["steps"] for r in same} == {4321}
                # Different values: one stored, the rest 409 (or 200 when they sent the winner's value).
                diff = await callers.burst(lambda i, p=player, d=decs[1]: (
                    "POST", f"/players/{p}/rewards", {"decision_id": d, "steps": 1000 + (i % 8)}))
                st = Counter(r.status_code for r in diff)
                assert st[201] == 1 and st[201] + st[200] + st[409] == 32, st
                won = next(r for r in diff if r.status_code == 201).json()["steps"]
                sent = [1000 + (i % 8) for i in range(32)]
                for i, r in enumerate(diff):
                    if r.status_code == 200:
                        assert sent[i] == won
                    elif r.status_code == 409:
                        assert sent[i] != won and r.json()["code"] == "reward_conflict"
                        assert r.headers["content-type"].startswith("application/problem+json")
                assert st[200] == sent.count(won) - 1 and st[409] == 32 - sent.count(won)
                items = history(api, player, key)
                assert [it["steps"] for it in items] == [4321, won]

    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        asyncio.run(main(api))


def test_simultaneous_different_dates_keep_days_in_date_order(server: LiveServer, key: str) -> None:
    async def main(api: httpx.Client) -> None:
        async with Callers(server.base_url, key, 16) as callers:
            for rnd in range(3):
                player = f"dates{rnd}"
                rs = await callers.burst(lambda i, p=player: (
                    "POST", f"/players/{p}/next-arm", {"date": (START_DATE + dt.timedelta(days=i % 8)).isoformat()}))
                st = Counter(r.status_code for r in rs)
                assert set(st) <= {200, 201, 409}, st
                for r in rs:
                    if r.status_code == 409:
                        assert r.json()["code"] in ("date_before_latest", "concurrent_decision")
                items = history(api, player, key)
                dates = [it["date"] for it in items]
                assert [it["day"] for it in items] == list(range(1, len(items) + 1))
                assert dates == sorted(set(dates)), dates  # one decision per date, days follow dates
                assert st[201] == len(items)
                by_date = {it["date"]: it["decision_id"] for it in items}
                for r in rs:
                    if r.status_code in (200, 201):
                        assert by_date[r.json()["date"]] == r.json()["decision_id"]

    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        asyncio.run(main(api))
