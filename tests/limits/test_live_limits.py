"""Oversized bodies are refused (413) without the server's memory growing; history pages are
capped; a configurable per-key rate limit answers 429 with Retry-After."""

from __future__ import annotations

import datetime as dt
import json
import socket
import time
from pathlib import Path

import httpx
import pytest

from sim.harness.api import START_DATE, LiveServer, bearer, create_experiment, egreedy_experiment, is_problem
from sim.harness.backends import Backend

MAX_BODY = 4096
PAGE_MAX = 5


@pytest.fixture(scope="module")
def server_env() -> dict[str, str]:
    return {"STRIDE_MAX_BODY_BYTES": str(MAX_BODY), "STRIDE_HISTORY_PAGE_MAX": str(PAGE_MAX)}


@pytest.fixture(scope="module")
def exp(server: LiveServer) -> tuple[int, str]:
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        exp_id, key, _ = create_experiment(api, egreedy_experiment("limits"))
    return exp_id, key


def _raw_oversized(port: int, path: str, key: str, size: int) -> tuple[bytes, int]:
    """Send headers declaring ``size`` bytes and then stream them; (the server's answer, bytes sent)."""
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {key}\r\n"
            f"Content-Type: application/json\r\nContent-Length: {size}\r\nConnection: close\r\n\r\n").encode()
    chunk = b" " * 65536
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(head)
        sent = 0
        try:
            while sent < size:
                s.sendall(chunk)
                sent += len(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed: it did not read the rest
        try:
            return s.recv(65536), sent
        except ConnectionResetError:
            return b"", sent


@pytest.mark.slow
def test_oversized_bodies_are_413_and_memory_does_not_grow(server: LiveServer, exp: tuple[int, str]) -> None:
    _, key = exp
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        # Exactly at the limit is read (and judged on content); one byte over is refused.
        body = json.dumps({"date": "2026-01-01"}).encode()
        at_limit = body + b" " * (MAX_BODY - len(body))
        r = api.post("/players/lim1/next-arm", content=at_limit, headers=bearer(key) | {"content-type": "application/json"})
        assert r.status_code in (200, 201), r.text
        r = api.post("/players/lim1/next-arm", content=at_limit + b" ",
                     headers=bearer(key) | {"content-type": "application/json"})
        assert r.status_code == 413 and is_problem(r) and r.json()["code"] == "payload_too_large"

        def chunks(n: int, size: int = 65536):
            for _ in range(n):
                yield b" " * size

        # Chunked (no Content-Length): refused once the limit is crossed.
        r = api.post("/players/lim1/rewards", content=chunks(4), headers=bearer(key) | {"content-type": "application/json"})
        assert r.status_code == 413 and is_problem(r)
        # Unauthenticated oversized bodies too (no work for anyone).
        r = api.post("/experiments", content=b"{" + b" " * (2 * MAX_BODY) + b"}")
        assert r.status_code in (401, 413) and is_problem(r)

        api.get("/healthz")
        rss0, peak0 = server.rss_kib(), server.rss_kib("VmHWM")
        total = 0
        for i in range(40):
            size = 16 * 1024 * 1024
            answer, sent = _raw_oversized(server.port, f"/players/lim{i % 3}/rewards", key, size)
            total += sent
            assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
            # The server answered at once and stopped reading: the upload could not go on.
            assert sent < size // 2, f"the server took {sent} bytes of a refused body"
        # And 40 chunked uploads of 4 MiB each through httpx.
        for _ in range(40):
            try:
                r = api.post("/players/lim1/rewards", content=chunks(64),
                             headers=bearer(key) | {"content-type": "application/json"})
                assert r.status_code == 413
            except httpx.WriteError:
                pass  # answered and closed before the upload finished: also a refusal
            total += 64 * 65536
        rss1, peak1 = server.rss_kib(), server.rss_kib("VmHWM")
        assert api.get("/healthz").status_code == 200
    grown_mib = (peak1 - peak0) / 1024
    print(f"offered {total / 2**20:.0f} MiB of oversized bodies; server RSS {rss0 / 1024:.1f} -> {rss1 / 1024:.1f} MiB, "
          f"peak {peak0 / 1024:.1f} -> {peak1 / 1024:.1f} MiB")
    # Peak RSS (VmHWM), so that a body buffered and freed again would still show.
    assert grown_mib < 16, f"server peak memory grew by {grown_mib:.1f} MiB after refused bodies"


def test_history_pages_are_capped(server: LiveServer, exp: tuple[int, str]) -> None:
    _, key = exp
    with httpx.Client(base_url=server.base_url, timeout=30) as api:
        for d in range(12):
            date = (START_DATE + dt.timedelta(days=d)).isoformat()
            assert api.post("/players/pager/next-arm", json={"date": date}, headers=bearer(key)).status_code == 201
        # Default and explicit page sizes never exceed the cap.
        r = api.get("/players/pager/history", headers=bearer(key))
        if r.status_code == 200:
            assert len(r.json()["items"]) <= PAGE_MAX
        else:  # a default above the configured cap is refused rather than honoured
            assert r.status_code == 422 and is_problem(r)
        r = api.get("/players/pager/history", params={"limit": PAGE_MAX}, headers=bearer(key))
        assert r.status_code == 200 and len(r.json()["items"]) == PAGE_MAX
        assert r.json()["next_after_day"] == PAGE_MAX
        for bad in (PAGE_MAX + 1, 10**6, 0, -1, "many"):
            r = api.get("/players/pager/history", params={"limit": bad}, headers=bearer(key))
            assert r.status_code == 422 and is_problem(r), (bad, r.status_code)
        # Following the pages gives all 12 in order, each page capped.
        days, after = [], 0
        while after is not None:
            page = api.get("/players/pager/history", params={"limit": PAGE_MAX, "after_day": after},
                           headers=bearer(key)).json()
            assert len(page["items"]) <= PAGE_MAX
            days += [it["day"] for it in page["items"]]
            after = page["next_after_day"]
        assert days == list(range(1, 13))
        # The summary's recent list is bounded too.
        assert len(api.get("/players/pager", headers=bearer(key)).json()["recent"]) <= 14


@pytest.mark.slow
def test_per_key_rate_limit_answers_429_with_retry_after(backend: Backend, tmp_path: Path) -> None:
    env = {"STRIDE_RATE_LIMIT_PER_S": "0.5", "STRIDE_RATE_LIMIT_BURST": "8"}  # slow refill: robust to a slow host
    with LiveServer(backend.url, tmp_path / "server.log", env=env) as server, \
            httpx.Client(base_url=server.base_url, timeout=30) as api:
        _, ka, _ = create_experiment(api, egreedy_experiment(f"rate-{backend.name}-{time.time_ns()}"))
        _, kb, _ = create_experiment(api, egreedy_experiment(f"rate2-{backend.name}-{time.time_ns()}"))
        statuses = []
        limited = None
        for _ in range(20):
            r = api.get("/players/nobody", headers=bearer(ka))
            statuses.append(r.status_code)
            if r.status_code == 429:
                limited = r
        assert statuses[:8] == [404] * 8, statuses  # the burst
        assert statuses.count(429) >= 10, statuses
        assert limited is not None and is_problem(limited) and limited.json()["code"] == "rate_limited"
        retry_after = int(limited.headers["Retry-After"])
        assert retry_after >= 1
        # Another key has its own bucket; probes are never limited.
        assert api.get("/players/nobody", headers=bearer(kb)).status_code == 404
        assert all(api.get("/healthz").status_code == 200 for _ in range(20))
        # After Retry-After seconds the key is served again.
        time.sleep(retry_after + 0.1)
        assert api.get("/players/nobody", headers=bearer(ka)).status_code == 404
