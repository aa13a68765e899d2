"""Request limits as one pure ASGI middleware: body size, load shedding and per-key rate limits.

- Body size: a request body over ``max_body_bytes`` is refused with 413 before the application
  sees it; the body is read at most ``max_body_bytes + 1`` bytes far, so an oversized upload
  cannot grow the server's memory.
- Load shedding: at most ``max_inflight`` requests are handled at once per process; one more is
  answered at once with 503 and ``Retry-After`` instead of queueing until it times out. And
  while the event loop lags more than ``max_lag_s`` behind (sustained overload: work that runs
  on the loop, such as SQLite units of work, keeps the in-flight count low while requests queue
  in front of it), new requests are shed the same way. The lag is measured by a 10 ms ticker;
  a burst handled within one loop iteration is not shed, only overload that persists.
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
import math
import time
from collections import OrderedDict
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
        exempt_paths: frozenset[str] = frozenset({"/healthz", "/readyz", "/metrics"}),
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.max_inflight = max_inflight
        self.buckets = TokenBuckets(rate_per_s, burst) if rate_per_s > 0 else None
        self.max_lag_s = max_lag_s
        self.exempt_paths = exempt_paths
        self.inflight = 0
        self.lag_s = 0.0
        self._ticker: asyncio.Task[None] | None = None

    TICK_S = 0.01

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

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if scope.get("path", "") in self.exempt_paths:
            await self.app(scope, receive, send)
            return
        if self._overloaded():
            await send_problem(
                scope,
                receive,
                send,
                503,
                "overloaded",
                "Service overloaded",
                "too many requests in progress; retry shortly",
                {"Retry-After": "1"},
            )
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
