"""The limits middleware on a small app of its own: 413, 503 shedding, 429 with Retry-After."""

from __future__ import annotations

import asyncio
import time

import httpx
from fastapi import FastAPI, Request

from app.api.limits import LimitsMiddleware, TokenBuckets


def _app(**limits) -> tuple[FastAPI, asyncio.Event, list[int]]:
    app = FastAPI()
    release = asyncio.Event()
    seen: list[int] = []

    @app.post("/echo")
    async def echo(request: Request) -> dict:
        body = await request.body()
        seen.append(len(body))
        return {"size": len(body)}

    @app.get("/slow")
    async def slow() -> dict:
        await release.wait()
        return {"ok": True}

    @app.get("/block")
    async def block() -> dict:
        time.sleep(0.03)  # work on the event loop, as SQLite units of work are
        return {"ok": True}

    @app.get("/healthz")
    async def healthz() -> dict:
        return {"ok": True}

    wrapped = LimitsMiddleware(app, **limits)
    return wrapped, release, seen  # type: ignore[return-value]


def _client(app) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t")


def test_oversized_body_is_refused_without_reaching_the_app() -> None:
    app, _, seen = _app(max_body_bytes=1000, max_inflight=10)

    async def run():
        async with _client(app) as c:
            ok = await c.post("/echo", content=b"x" * 1000)
            big = await c.post("/echo", content=b"x" * 1001)

            async def stream():
                for _ in range(100):
                    yield b"y" * 100

            chunked = await c.post("/echo", content=stream())
            return ok, big, chunked

    ok, big, chunked = asyncio.run(run())
    assert ok.status_code == 200 and ok.json() == {"size": 1000}
    for r in (big, chunked):
        assert r.status_code == 413
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["code"] == "payload_too_large"
    assert seen == [1000]


def test_load_is_shed_with_fast_503_and_probes_still_answer() -> None:
    app, release, _ = _app(max_body_bytes=1000, max_inflight=3)

    async def run():
        async with _client(app) as c:
            slow = [asyncio.create_task(c.get("/slow")) for _ in range(3)]
            await asyncio.sleep(0.05)
            shed = await c.get("/slow")
            probe = await c.get("/healthz")
            release.set()
            done = await asyncio.gather(*slow)
            after = await c.get("/slow")
            return shed, probe, done, after

    shed, probe, done, after = asyncio.run(run())
    assert shed.status_code == 503
    assert shed.headers["retry-after"] == "1"
    assert shed.json()["code"] == "overloaded"
    assert probe.status_code == 200
    assert [r.status_code for r in done] == [200, 200, 200]
    assert after.status_code == 200


def test_rate_limit_per_key_with_retry_after() -> None:
    app, release, _ = _app(max_body_bytes=1000, max_inflight=10, rate_per_s=0.5, burst=2)
    release.set()

    async def run():
        async with _client(app) as c:
            a = [await c.get("/slow", headers={"Authorization": "Bearer key-a"}) for _ in range(3)]
            b = await c.get("/slow", headers={"Authorization": "Bearer key-b"})
            return a, b

    a, b = asyncio.run(run())
    assert [r.status_code for r in a] == [200, 200, 429]
    assert a[2].json()["code"] == "rate_limited"
    assert int(a[2].headers["retry-after"]) == 2
    assert b.status_code == 200


def test_token_bucket_refills_at_its_rate() -> None:
    now = [0.0]
    buckets = TokenBuckets(rate_per_s=2.0, burst=2, max_keys=2, clock=lambda: now[0])
    assert buckets.take("k") == 0 and buckets.take("k") == 0
    assert buckets.take("k") == 0.5
    now[0] = 0.5
    assert buckets.take("k") == 0
    buckets.take("x")
    buckets.take("y")  # evicts "k", the least recently used
    assert "k" not in buckets._buckets and len(buckets._buckets) == 2


def test_sustained_event_loop_lag_is_shed_and_recovers() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_lag_s=0.02)

    async def run():
        async with _client(app) as c:
            first = await c.get("/block")  # starts the lag ticker
            loaded = await asyncio.gather(*(c.get("/block") for _ in range(20)))
            for _ in range(5):  # overload persisting over several loop iterations
                loaded += await asyncio.gather(*(c.get("/block") for _ in range(5)))
            probe = await c.get("/healthz")
            await asyncio.sleep(0.1)  # idle: the ticker sees the loop on time again
            after = await c.get("/block")
            return first, loaded, probe, after

    first, loaded, probe, after = asyncio.run(run())
    assert first.status_code == 200
    codes = [r.status_code for r in loaded]
    assert codes.count(503) >= 1 and codes.count(200) >= 1, codes
    shed = next(r for r in loaded if r.status_code == 503)
    assert shed.json()["code"] == "overloaded" and shed.headers["retry-after"] == "1"
    assert probe.status_code == 200
    assert after.status_code == 200


def test_lag_shedding_off_by_zero() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_lag_s=0.0)

    async def run():
        async with _client(app) as c:
            return await asyncio.gather(*(c.get("/block") for _ in range(15)))

    assert [r.status_code for r in asyncio.run(run())] == [200] * 15
