"""The client's retries, errors, latency records and pagination, on a mock transport."""

from __future__ import annotations

import asyncio
import datetime as dt

import httpx
import pytest

from sim.replay.client import ApiError, Recorder, StrideClient, percentiles


def run(handler, fn, **kw):
    async def go():
        async with StrideClient("http://mock", key="k", transport=httpx.MockTransport(handler), backoff=0.001,
                                **kw) as client:
            return await fn(client), client.recorder
    return asyncio.run(go())


def test_shed_answers_are_retried_with_backoff_then_succeed() -> None:
    calls = []

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request)
        if len(calls) <= 2:
            return httpx.Response(503, headers={"Retry-After": "0"}, json={"code": "overloaded"})
        return httpx.Response(201, json={"decision_id": "d", "day": 1, "arm": {"index": 0}})

    out, rec = run(handler, lambda c: c.next_arm("7", dt.date(2026, 1, 2)))
    assert out["decision_id"] == "d" and len(calls) == 3
    assert calls[0].headers["authorization"] == "Bearer k"
    assert calls[0].url.path == "/players/7/next-arm" and calls[0].content == b'{"date":"2026-01-02"}'
    assert rec.retries["next_arm"] == 2 and rec.statuses["next_arm"] == {201: 1}


def test_gives_up_after_the_retry_budget() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(429, json={"code": "rate_limited"})

    with pytest.raises(ApiError) as err:
        run(handler, lambda c: c.player("1"), retries=2)
    assert err.value.status == 429 and err.value.code == "rate_limited"


def test_connect_errors_are_retried_but_a_maybe_sent_create_is_not() -> None:
    attempts = {"n": 0}

    def flaky(request: httpx.Request) -> httpx.Response:
        attempts["n"] += 1
        if attempts["n"] == 1:
            raise httpx.ConnectError("refused", request=request)
        return httpx.Response(201, json={"id": 5})

    out, rec = run(flaky, lambda c: c.create_experiment({"name": "x"}))
    assert out == {"id": 5} and rec.retries["create_experiment"] == 1

    def timeout(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=request)

    with pytest.raises(ApiError, match="no answer"):
        run(timeout, lambda c: c.create_experiment({"name": "x"}))


def test_unexpected_status_raises_with_the_problem_code_and_detail() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(409, json={"code": "reward_conflict", "detail": "already has steps=3"},
                              headers={"content-type": "application/problem+json"})

    with pytest.raises(ApiError) as err:
        run(handler, lambda c: c.post_reward("1", "dec_x", 4))
    assert err.value.status == 409 and "reward_conflict" in str(err.value) and "steps=3" in str(err.value)


def test_history_follows_pages() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        after = int(request.url.params.get("after_day", 0))
        items = [{"day": d} for d in range(after + 1, min(after + 3, 5) + 1)]
        return httpx.Response(200, json={"items": items, "next_after_day": items[-1]["day"] if items[-1]["day"] < 5 else None})

    out, rec = run(handler, lambda c: c.history("p", page_size=3))
    assert [i["day"] for i in out] == [1, 2, 3, 4, 5] and len(rec.latencies["history"]) == 2


def test_concurrency_bounds_requests_in_flight() -> None:
    state = {"now": 0, "max": 0}

    async def handler(request: httpx.Request) -> httpx.Response:
        state["now"] += 1
        state["max"] = max(state["max"], state["now"])
        await asyncio.sleep(0.005)
        state["now"] -= 1
        return httpx.Response(200, json={})

    async def many(c: StrideClient):
        await asyncio.gather(*(c.player(str(i)) for i in range(30)))

    run(handler, many, concurrency=4)
    assert state["max"] == 4


def test_percentiles_and_summary() -> None:
    assert percentiles([]) == {"p50": None, "p95": None, "p99": None}
    p = percentiles([i / 1000 for i in range(1, 101)])
    assert p["p50"] == pytest.approx(50.5) and p["p99"] == pytest.approx(99.01)
    rec = Recorder()
    rec.record("a", 0.002, 200)
    rec.record("a", 0.004, 201)
    s = rec.summary(elapsed=2.0)
    assert s["requests"] == 2 and s["throughput_rps"] == 1.0 and s["operations"]["a"]["statuses"] == {200: 1, 201: 1}
