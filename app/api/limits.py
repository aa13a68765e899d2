"""Request limits as one pure ASGI middleware: body size, load shedding and per-key rate limits.

- Body size: a request body over ``max_body_bytes`` is refused with 413 before the application
  sees it; the body is read at most ``max_body_bytes + 1`` bytes far, so an oversized upload
  cannot grow the server's memory.
- Load shedding, answered at once with 503 ``overloaded`` and ``Retry-After`` instead of
  queueing until the client times out:

  * Queue bound (``max_queue``). Work that runs on the event loop without yielding (SQLite
    units of work) keeps the in-flight count at ~1 while requests wait for the loop, and a
    request could only be refused once the loop reached it, after the backlog. So requests
    take turns: one that finds the loop free in this iteration starts at once (the cheap path);
    the others register in a FIFO, and a pump gives ``TURNS_PER_ITERATION`` (1) waiting
    request(s) their turn per loop iteration. Between two iterations the loop polls its sockets
    again, so a request that finds ``max_queue`` others waiting is refused within a few
    requests' time, before any work of its own; an admitted request waits for at most
    ``max_queue`` others.
  * Queue-wait deadline (``max_wait_s``, 0 = off): a request that waited longer than this for
    its turn is refused instead of processed.
  * In-flight cap (``max_inflight``): at most this many requests are handled at once (work
    that awaits a thread pool, such as PostgreSQL units of work).
  * Loop lag (``max_lag_s``): while the event loop lags more than this behind (a 10 ms ticker
    measures it), new requests are shed; only overload that persists, not a burst.

  The 503 body is pre-rendered (the same RFC 9457 problem+json as ``problem()`` builds, with
  the request's path as ``instance``), so refusing costs little of the loop it protects.
- Rate limit: a token bucket per API key (``rate_per_s`` tokens a second, ``burst`` deep; off
  when ``rate_per_s`` is 0); a request beyond it gets 429 with ``Retry-After``. Buckets are keyed
  by a digest of the key, never the key itself, and are per process.

Probes (``exempt_paths``) bypass shedding and rate limits, so a saturated server still reports
its health. Every refusal is an RFC 9457 ``application/problem+json`` body.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import math
import time
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from starlette.requests import Request

from app.api.problems import problem

__all__ = ["LimitsMiddleware", "TokenBuckets"]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


async def send_problem(
    scope: Scope,
    receive: Receive,
    send: Send,
    status: int,
    code: str,
    title: str,
    detail: str,
    headers: dict[str, str] | None = None,
) -> None:
    """Answer with the service's problem+json (the same builder as every other error)."""
    response = problem(Request(scope), status, code, detail, title=title, headers=headers)
    await response(scope, receive, send)


def _json(value: Any) -> str:
    """As starlette's JSONResponse renders it."""
    return json.dumps(value, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":"))


# The body problem() renders for this refusal, split around "instance" (the request's path).
_OVERLOADED_HEAD, _OVERLOADED_TAIL = (
    part.encode()
    for part in _json(
        {
            "type": "urn:stride:problem:overloaded",
            "title": "Service overloaded",
            "status": 503,
            "detail": "too many requests in progress; retry shortly",
            "instance": "\0",
            "code": "overloaded",
        }
    ).split('"\\u0000"')
)


def _instance(scope: Scope) -> str:
    """The path as starlette's ``Request.url.path`` gives it (``problem()``'s ``instance``)."""
    return str(scope.get("path", "")).replace("?", "%3F").replace("#", "%23").replace("\\", "%5C")


async def send_overloaded(scope: Scope, send: Send) -> None:
    """The 503 ``overloaded`` problem+json, without building a Request or a Response."""
    body = _OVERLOADED_HEAD + _json(_instance(scope)).encode() + _OVERLOADED_TAIL
    await send(
        {
            "type": "http.response.start",
            "status": 503,
            "headers": [
                (b"content-length", str(len(body)).encode()),
                (b"content-type", b"application/problem+json"),
                (b"retry-after", b"1"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class TokenBuckets:
    """Token buckets keyed by string, at most ``max_keys`` remembered (least recently used go)."""

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        max_keys: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.rate, self.burst, self.max_keys, self.clock = rate_per_s, float(burst), max_keys, clock
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def take(self, key: str) -> float:
        """Take one token; returns 0 if granted, else the seconds until one is available."""
        now = self.clock()
        tokens, last = self._buckets.pop(key, (self.burst, now))
        tokens = min(self.burst, tokens + (now - last) * self.rate)
        wait = 0.0
        if tokens >= 1.0:
            tokens -= 1.0
        else:
            wait = (1.0 - tokens) / self.rate
        self._buckets[key] = (tokens, now)
        if len(self._buckets) > self.max_keys:
            self._buckets.popitem(last=False)
        return wait


class LimitsMiddleware:
    def __init__(
        self,
        app: ASGIApp,
        *,
        max_body_bytes: int,
        max_inflight: int,
        rate_per_s: float = 0.0,
        burst: int = 1,
        max_lag_s: float = 0.0,
        max_queue: int = 0,
        max_wait_s: float = 0.0,
        exempt_paths: frozenset[str] = frozenset({"/healthz", "/readyz", "/metrics"}),
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_inflight = max_inflight
        self.buckets = TokenBuckets(rate_per_s, burst) if rate_per_s > 0 else None
        self.max_lag_s = max_lag_s
        self.max_queue = max_queue
        self.max_wait_s = max_wait_s
        self.exempt_paths = exempt_paths
        self.inflight = 0
        # Requests registered and waiting for their turn (a future each, and when they came).
        self._waiting: deque[tuple[asyncio.Future[bool], float]] = deque()
        self._pump_loop: asyncio.AbstractEventLoop | None = None
        self._pumping = False
        self._started = False  # a request started without waiting in this loop iteration
        self.lag_s = 0.0
        self._ticker: asyncio.Task[None] | None = None

    TICK_S = 0.01
    # Turns given per loop iteration. 1 polls the sockets after every request, so a request that
    # must be shed is answered quickly; more turns save little at saturation and can leave shed
    # answers waiting behind a queue of work (docs/load.md, "Fast shedding").
    TURNS_PER_ITERATION = 1

    async def _tick(self) -> None:
        """Measures how late the event loop runs a 10 ms sleep: its lag behind ready work."""
        while True:
            start = time.monotonic()
            await asyncio.sleep(self.TICK_S)
            self.lag_s = time.monotonic() - start - self.TICK_S

    def _overloaded(self) -> bool:
        if self.inflight >= self.max_inflight:
            return True
        if self.max_lag_s <= 0:
            return False
        ticker = self._ticker
        if ticker is None or ticker.done() or ticker.get_loop() is not asyncio.get_running_loop():
            self.lag_s = 0.0
            self._ticker = asyncio.get_running_loop().create_task(self._tick())
            if ticker is not None and not ticker.done():
                with contextlib.suppress(RuntimeError):  # its loop is closed already
                    ticker.cancel()
        return self.lag_s > self.max_lag_s

    @property
    def queued(self) -> int:
        return len(self._waiting)

    async def _turn(self) -> bool:
        """Waits for this request's turn; False if it is to be refused instead."""
        if self.max_queue > 0 and len(self._waiting) >= self.max_queue:
            return False
        loop = asyncio.get_running_loop()
        if self._pump_loop is not loop:  # another event loop than the last one (tests)
            old = self._pump_loop
            if old is not None and old.is_running() and (self._waiting or self._pumping):
                return True  # that loop, in another thread, has requests taking turns: no turns here
            self._waiting.clear()
            self._pump_loop, self._pumping, self._started = loop, False, False
        if not self._waiting and not self._started:
            # Nobody waits and nothing started in this iteration yet: go at once (the cheap path
            # of a loop that keeps up); the requests read with this one will wait their turn.
            self._started = True
            loop.call_soon(self._next_iteration)
            return True
        turn: asyncio.Future[bool] = loop.create_future()
        entry = (turn, time.monotonic())
        self._waiting.append(entry)
        if not self._pumping:
            self._pumping = True
            loop.call_soon(self._pump)
        try:
            return await turn
        finally:
            if turn.cancelled():
                with contextlib.suppress(ValueError):
                    self._waiting.remove(entry)

    def _next_iteration(self) -> None:
        self._started = False

    def _pump(self) -> None:
        """Gives the next ``TURNS_PER_ITERATION`` waiting requests their turn, once per iteration.

        So between two groups of turns the loop polls its sockets again: requests that came
        meanwhile register (or are refused) within a few requests' time, however long the queue."""
        waiting = self._waiting
        now = time.monotonic()
        granted = 0
        while waiting and granted < self.TURNS_PER_ITERATION:
            turn, since = waiting.popleft()
            if turn.done():
                continue
            if self.max_wait_s > 0 and now - since > self.max_wait_s:
                turn.set_result(False)  # waited too long: refused (cheap), the next one too
                continue
            turn.set_result(True)
            granted += 1
        if waiting:
            asyncio.get_running_loop().call_soon(self._pump)
        else:
            self._pumping = False

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if scope.get("path", "") in self.exempt_paths:
            await self.app(scope, receive, send)
            return
        if (self.max_queue > 0 or self.max_wait_s > 0) and not await self._turn():
            await send_overloaded(scope, send)
            return
        if self._overloaded():
            await send_overloaded(scope, send)
            return
        if self.buckets is not None:
            key = _bearer_digest(scope)
            if key is not None:
                wait = self.buckets.take(key)
                if wait > 0:
                    await send_problem(
                        scope,
                        receive,
                        send,
                        429,
                        "rate_limited",
                        "Too many requests",
                        "the rate limit of this API key is exceeded",
                        {"Retry-After": str(max(1, math.ceil(wait)))},
                    )
                    return
        self.inflight += 1
        try:
            body = await self._read_body(scope, receive)
            if body is None:
                await send_problem(
                    scope,
                    receive,
                    send,
                    413,
                    "payload_too_large",
                    "Content too large",
                    f"The request body exceeds {self.max_body_bytes} bytes.",
                )
                return
            await self.app(scope, _replay(body, receive), send)
        finally:
            self.inflight -= 1

    async def _read_body(self, scope: Scope, receive: Receive) -> bytes | None:
        """The whole body, or None once it is over the limit (then nothing more is read)."""
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    if int(value) > self.max_body_bytes:
                        return None
                except ValueError:
                    return None
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body_bytes:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        return b"".join(chunks)


def _bearer_digest(scope: Scope) -> str | None:
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            return hashlib.sha256(value).hexdigest()
    return None


def _replay(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
