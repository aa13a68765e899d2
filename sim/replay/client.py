"""An async HTTP client of the Stride API with bounded concurrency, retries and latency records.

One ``StrideClient`` holds one ``httpx.AsyncClient`` whose connection pool is capped at
``concurrency`` connections; a semaphore of the same size bounds the requests in flight (also
for in-process ASGI transports, which have no pool). Every logical call is timed end to end
(including retries) and recorded per operation in a ``Recorder``.

Retries: a request that never reached the server (connect error or timeout) is retried for every
call; 503 and 429 answers (load shed before any work, honouring ``Retry-After``) and broken
connections or read timeouts are retried only for idempotent calls (next-arm on a date, posting
the same reward, reads). Back-off is exponential with full jitter, capped.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import random
import time
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

__all__ = ["ApiError", "Recorder", "StrideClient", "percentiles"]

_NEVER_SENT = (httpx.ConnectError, httpx.ConnectTimeout, httpx.PoolTimeout)
_MAYBE_SENT = (httpx.ReadTimeout, httpx.WriteTimeout, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)
_SHED = (429, 503)


class ApiError(Exception):
    """An unexpected answer: ``status`` (0 if no answer), the problem ``code`` and the body."""

    def __init__(self, method: str, path: str, status: int, body: Any, detail: str = "") -> None:
        self.method, self.path, self.status, self.body = method, path, status, body
        self.code = body.get("code") if isinstance(body, dict) else None
        msg = f"{method} {path} -> {status or 'no answer'}"
        if self.code:
            msg += f" ({self.code})"
        if isinstance(body, dict) and body.get("detail"):
            msg += f": {body['detail']}"
        elif detail:
            msg += f": {detail}"
        super().__init__(msg)


def percentiles(samples: Iterable[float], qs: Iterable[float] = (50, 95, 99)) -> dict[str, float | None]:
    """{"p50": ..., ...} in milliseconds of samples given in seconds (None if there are none)."""
    arr = np.asarray(list(samples), dtype=np.float64)
    out: dict[str, float | None] = {}
    for q in qs:
        key = f"p{q:g}"
        out[key] = None if arr.size == 0 else round(float(np.percentile(arr, q)) * 1000.0, 3)
    return out


@dataclass
class Recorder:
    """Latencies (seconds) per operation, answer statuses per operation, and retry counts."""

    latencies: dict[str, list[float]] = field(default_factory=dict)
    statuses: dict[str, Counter[int]] = field(default_factory=dict)
    retries: Counter[str] = field(default_factory=Counter)
    started: float = field(default_factory=time.perf_counter)

    def record(self, op: str, seconds: float, status: int) -> None:
        self.latencies.setdefault(op, []).append(seconds)
        self.statuses.setdefault(op, Counter())[status] += 1

    def merge(self, other: Recorder) -> None:
        for op, lat in other.latencies.items():
            self.latencies.setdefault(op, []).extend(lat)
        for op, st in other.statuses.items():
            self.statuses.setdefault(op, Counter()).update(st)
        self.retries.update(other.retries)

    @property
    def requests(self) -> int:
        return sum(len(v) for v in self.latencies.values())

    def summary(self, elapsed: float | None = None) -> dict[str, Any]:
        """Per-operation count and p50/p95/p99 (ms), all operations together, and throughput."""
        if elapsed is None:
            elapsed = time.perf_counter() - self.started
        ops = {
            op: {"requests": len(lat), **percentiles(lat), "statuses": dict(sorted(self.statuses[op].items()))}
            for op, lat in sorted(self.latencies.items())
        }
        everything = [x for lat in self.latencies.values() for x in lat]
        return {
            "requests": len(everything),
            "elapsed_s": round(elapsed, 3),
            "throughput_rps": round(len(everything) / elapsed, 1) if elapsed > 0 else None,
            "latency_ms": percentiles(everything),
            "retries": dict(self.retries),
            "operations": ops,
        }


def _body(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        return response.text


def _retry_after(response: httpx.Response) -> float | None:
    value = response.headers.get("retry-after")
    try:
        return None if value is None else max(0.0, float(value))
    except ValueError:
        return None


class StrideClient:
    """The Stride API over one connection pool.

    ``transport``: an httpx async transport (e.g. ``httpx.ASGITransport(app)`` to call an app in
    process); by default a real HTTP transport with ``concurrency`` pooled connections.
    ``key``: the default bearer key; each call may pass another (admin and client keys share the
    pool).
    """

    def __init__(
        self,
        base_url: str,
        *,
        key: str | None = None,
        concurrency: int = 32,
        timeout: float = 30.0,
        retries: int = 6,
        backoff: float = 0.05,
        max_backoff: float = 2.0,
        transport: httpx.AsyncBaseTransport | None = None,
        recorder: Recorder | None = None,
        rng: random.Random | None = None,
    ) -> None:
        if concurrency < 1:
            raise ValueError("concurrency must be >= 1")
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
        if transport is None:
            # The pool limits belong to the transport: a client given a transport ignores its own.
            transport = httpx.AsyncHTTPTransport(limits=limits)
        self._http = httpx.AsyncClient(
            base_url=base_url, transport=transport, timeout=httpx.Timeout(timeout), limits=limits
        )
        self.key = key
        self.concurrency = concurrency
        self.retries = retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        self.recorder = recorder if recorder is not None else Recorder()
        self._sem = asyncio.Semaphore(concurrency)
        self._rng = rng or random.Random(0)

    async def __aenter__(self) -> StrideClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    # --- the request loop ---------------------------------------------------------------------

    def _delay(self, attempt: int, hint: float | None) -> float:
        cap = min(self.max_backoff, self.backoff * 2**attempt)
        delay = self._rng.uniform(0.0, cap)
        return delay if hint is None else min(self.max_backoff, max(delay, hint))

    async def request(
        self,
        method: str,
        path: str,
        *,
        op: str,
        json: Any = None,
        params: Mapping[str, Any] | None = None,
        key: str | None = None,
        expect: tuple[int, ...] = (200,),
        idempotent: bool = True,
    ) -> tuple[int, Any]:
        """(status, parsed body) of an answer whose status is in ``expect``; else ``ApiError``."""
        key = key or self.key
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        start = time.perf_counter()
        attempt = 0
        while True:
            hint: float | None = None
            try:
                async with self._sem:
                    response = await self._http.request(method, path, json=json, params=params, headers=headers)
            except _NEVER_SENT as exc:
                error: Exception | None = exc
            except _MAYBE_SENT as exc:
                if not idempotent:
                    self.recorder.record(op, time.perf_counter() - start, 0)
                    raise ApiError(method, path, 0, None, repr(exc)) from exc
                error = exc
            else:
                error = None
                if response.status_code in _SHED and attempt < self.retries:
                    hint = _retry_after(response)
                else:
                    status = response.status_code
                    body = _body(response)
                    self.recorder.record(op, time.perf_counter() - start, status)
                    if status not in expect:
                        raise ApiError(method, path, status, body)
                    return status, body
            if attempt >= self.retries:
                self.recorder.record(op, time.perf_counter() - start, 0)
                raise ApiError(method, path, 0, None, f"gave up after {attempt + 1} attempts: {error!r}")
            self.recorder.retries[op] += 1
            await asyncio.sleep(self._delay(attempt, hint))
            attempt += 1

    # --- the API ------------------------------------------------------------------------------

    async def ready(self) -> bool:
        try:
            response = await self._http.get("/readyz")
        except httpx.HTTPError:
            return False
        return response.status_code == 200

    async def create_experiment(self, body: Mapping[str, Any], *, key: str | None = None) -> dict[str, Any]:
        # Not idempotent (a second create would clash on the name): retried only if never sent.
        _, out = await self.request(
            "POST", "/experiments", op="create_experiment", json=body, key=key, expect=(201,), idempotent=False
        )
        return out  # type: ignore[no-any-return]

    async def create_key(self, experiment_id: int, *, label: str | None = None, key: str | None = None) -> str:
        _, out = await self.request(
            "POST", f"/experiments/{experiment_id}/keys", op="create_key", json={"label": label} if label else {},
            key=key, expect=(201,), idempotent=False,
        )
        return str(out["key"])

    async def next_arm(self, player_id: str, date: dt.date, *, key: str | None = None,
                       **fields: Any) -> dict[str, Any]:
        """``fields``: next-arm's optional ones (``available_arms``, ``plan_id``)."""
        _, out = await self.request(
            "POST", f"/players/{player_id}/next-arm", op="next_arm", json={"date": date.isoformat(), **fields},
            key=key, expect=(200, 201),
        )
        return out  # type: ignore[no-any-return]

    async def plan(self, player_id: str, start: dt.date, days: int, *, key: str | None = None,
                   available_arms: list[str] | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {"start_date": start.isoformat(), "days": days}
        if available_arms is not None:
            body["available_arms"] = available_arms
        _, out = await self.request("POST", f"/players/{player_id}/plan", op="plan", json=body, key=key,
                                    expect=(201,), idempotent=False)
        return out  # type: ignore[no-any-return]

    async def post_delivery(self, player_id: str, decision_id: str, delivered: bool, *,
                            key: str | None = None) -> tuple[int, dict[str, Any]]:
        """(status, body): 201 stored, 200 the same answer again (idempotent)."""
        return await self.request(
            "POST", f"/players/{player_id}/decisions/{decision_id}/delivery", op="delivery",
            json={"delivered": delivered}, key=key, expect=(200, 201),
        )

    async def post_reward(
        self, player_id: str, decision_id: str, steps: int, *, key: str | None = None,
        expect: tuple[int, ...] = (200, 201),
    ) -> tuple[int, dict[str, Any]]:
        """(status, body): 201 stored, 200 the same value again (idempotent)."""
        status, out = await self.request(
            "POST", f"/players/{player_id}/rewards", op="reward",
            json={"decision_id": decision_id, "steps": int(steps)}, key=key, expect=expect,
        )
        return status, out

    async def player(self, player_id: str, *, key: str | None = None) -> dict[str, Any]:
        _, out = await self.request("GET", f"/players/{player_id}", op="player", key=key)
        return out  # type: ignore[no-any-return]

    async def history(self, player_id: str, *, key: str | None = None, page_size: int = 500) -> list[dict[str, Any]]:
        """Every decision of the player, oldest first, following ``next_after_day`` pages."""
        items: list[dict[str, Any]] = []
        after: int | None = None
        for _ in range(100_000):  # bounded: a server that never ends its pages is a defect
            params: dict[str, Any] = {"limit": page_size}
            if after is not None:
                params["after_day"] = after
            _, page = await self.request("GET", f"/players/{player_id}/history", op="history", params=params, key=key)
            items.extend(page["items"])
            after = page.get("next_after_day")
            if after is None:
                return items
        raise ApiError("GET", f"/players/{player_id}/history", 200, None, "pagination did not end")

    async def refresh_priors(self, experiment_id: int, *, key: str | None = None) -> dict[str, Any]:
        """POST /experiments/{id}/priors: a prior snapshot of the rewards logged up to now (201),
        or the one already made for that cut-off (200)."""
        _, out = await self.request(
            "POST", f"/experiments/{experiment_id}/priors", op="refresh_priors", key=key, expect=(200, 201),
        )
        return out  # type: ignore[no-any-return]

    async def delete_player(self, player_id: str, *, key: str | None = None) -> None:
        await self.request("DELETE", f"/players/{player_id}", op="delete_player", key=key, expect=(204, 200))
