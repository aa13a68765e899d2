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


def _timed(c: httpx.AsyncClient, path: str, t0: float):
    async def one():
        r = await c.get(path)
        return r, time.monotonic() - t0

    return one()


def test_queue_bound_sheds_the_excess_at_once_before_any_blocking_work() -> None:
    # Each /block holds the loop 30 ms without yielding, as a SQLite unit of work does: the
    # in-flight count stays at 1, so only the queue bound can refuse before the work runs.
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_queue=3)

    async def run():
        async with _client(app) as c:
            t0 = time.monotonic()
            answers = await asyncio.gather(*(_timed(c, "/block", t0) for _ in range(20)))
            after = await c.get("/block")
            return answers, after

    answers, after = asyncio.run(run())
    codes = [r.status_code for r, _ in answers]
    # One starts at once; 3 wait their turn (max_queue); the other 16 are refused.
    assert codes.count(200) == 4 and codes.count(503) == 16, codes
    second_ok = sorted(t for r, t in answers if r.status_code == 200)[1]
    for r, t in answers:
        if r.status_code == 503:
            # Refused while the first request held the loop, before the second one ran: not
            # after the backlog (without the bound, all 20 are served, the last after 600 ms).
            assert t < second_ok, (t, second_ok)
            assert r.headers["content-type"] == "application/problem+json"
            assert r.headers["retry-after"] == "1"
            assert r.json()["code"] == "overloaded"
    assert after.status_code == 200
    assert app.queued == 0 and app.inflight == 0


def test_without_the_queue_bound_a_burst_on_a_blocked_loop_is_all_served() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=3)

    async def run():
        async with _client(app) as c:
            return await asyncio.gather(*(c.get("/block") for _ in range(8)))

    # max_inflight alone never trips: each request runs to its end without yielding.
    assert [r.status_code for r in asyncio.run(run())] == [200] * 8


def test_queue_wait_deadline_refuses_what_waited_too_long() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_wait_s=0.02)
    turns = LimitsMiddleware.TURNS_PER_ITERATION

    async def run():
        t0 = time.monotonic()
        answers = await asyncio.gather(*(_asgi_get(app, "/block", t0) for _ in range(turns + 6)))
        after = await _asgi_get(app, "/block", time.monotonic())
        return answers, after

    answers, after = asyncio.run(run())
    codes = [code for code, _ in answers]
    # The first starts at once; the others register once it is done (they run on the loop after
    # it). The next iteration gives `turns` of them their turn after ~0 ms of waiting; the rest
    # get theirs after those ran (30 ms each), past the deadline: all refused at that moment.
    assert codes == [200] * (1 + turns) + [503] * 5, codes
    refused = [t for code, t in answers if code == 503]
    assert max(refused) - min(refused) < 0.01, refused  # all in one go, none after more work
    assert after[0] == 200 and app.queued == 0


def test_probes_are_exempt_from_the_queue_bound() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_queue=1, max_wait_s=0.001)

    async def run():
        async with _client(app) as c:
            return await asyncio.gather(*(c.get(p) for p in ["/block"] * 6 + ["/healthz"] * 3))

    codes = [r.status_code for r in asyncio.run(run())]
    assert codes[-3:] == [200, 200, 200] and 503 in codes[:6], codes


def test_the_pre_rendered_503_is_what_problem_renders() -> None:
    from starlette.requests import Request as StarletteRequest

    from app.api.limits import send_overloaded
    from app.api.problems import problem

    for path in ["/players/p1/next-arm", "/x/ä b?#\\\"q"]:
        scope = {"type": "http", "path": path, "headers": [(b"host", b"t")], "query_string": b""}
        sent: list[dict] = []

        async def send(message, sent=sent):
            sent.append(message)

        asyncio.run(send_overloaded(scope, send))
        expected = problem(
            StarletteRequest(scope),
            503,
            "overloaded",
            "too many requests in progress; retry shortly",
            title="Service overloaded",
            headers={"Retry-After": "1"},
        )
        assert sent[0]["status"] == 503
        assert sent[1]["body"] == expected.body
        assert sorted(sent[0]["headers"]) == sorted(expected.raw_headers)


def test_body_cap_and_rate_limit_unchanged_with_the_queue_bound() -> None:
    app, release, seen = _app(max_body_bytes=1000, max_inflight=10, rate_per_s=0.5, burst=2, max_queue=64)
    release.set()

    async def run():
        async with _client(app) as c:
            big = await c.post("/echo", content=b"x" * 1001)
            a = [await c.get("/slow", headers={"Authorization": "Bearer key-a"}) for _ in range(3)]
            return big, a

    big, a = asyncio.run(run())
    assert big.status_code == 413 and big.json()["code"] == "payload_too_large" and seen == []
    assert [r.status_code for r in a] == [200, 200, 429]
    assert a[2].json()["code"] == "rate_limited" and int(a[2].headers["retry-after"]) == 2


async def _asgi_get(app, path: str, t0: float) -> tuple[int, float]:
    """One GET straight through the ASGI interface (no client in between): status and time."""
    scope = {"type": "http", "method": "GET", "path": path, "raw_path": path.encode(), "root_path": "",
             "query_string": b"", "headers": [(b"host", b"t")], "scheme": "http", "http_version": "1.1",
             "server": ("t", 80), "client": ("c", 1)}
    status: list[int] = []

    async def receive():
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message):
        if message["type"] == "http.response.start":
            status.append(message["status"])

    await app(scope, receive, send)
    return status[0], time.monotonic() - t0


def test_requests_take_turns_so_one_that_comes_while_the_queue_drains_is_refused_quickly() -> None:
    # The queue gets a few turns per loop iteration, so the loop reads (and refuses) new
    # requests between them, not only after the whole backlog has run.
    turns = LimitsMiddleware.TURNS_PER_ITERATION
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_queue=2 * turns)

    async def run():
        t0 = time.monotonic()
        first = [asyncio.create_task(_asgi_get(app, "/block", t0)) for _ in range(1 + 2 * turns)]
        await asyncio.sleep(0)  # the first has run, 2 x turns wait: the next iteration gives turns
        second = [asyncio.create_task(_asgi_get(app, "/block", t0)) for _ in range(2 * turns)]
        return await asyncio.gather(*first), await asyncio.gather(*second)

    first, second = asyncio.run(run())
    assert [code for code, _ in first] == [200] * (1 + 2 * turns)
    last_of_first = max(t for _, t in first)
    refused = [t for code, t in second if code == 503]
    # The second wave comes as `turns` of the first get theirs: `turns` still wait, so `turns`
    # more fit and `turns` are refused at once, while 2 x turns of the first (30 ms each) are
    # still to run.
    assert len(refused) == turns and max(refused) < last_of_first - 0.05, (second, last_of_first)
    assert app.queued == 0


def test_turns_start_afresh_on_a_new_event_loop() -> None:
    app, _, _ = _app(max_body_bytes=1000, max_inflight=1000, max_queue=3)

    async def burst():
        t0 = time.monotonic()
        return [code for code, _ in await asyncio.gather(*(_asgi_get(app, "/block", t0) for _ in range(8)))]

    for _ in range(2):  # the second asyncio.run is another loop: nothing of the first is left
        codes = asyncio.run(burst())
        assert codes.count(200) == 4 and codes.count(503) == 4, codes
        assert app.queued == 0
