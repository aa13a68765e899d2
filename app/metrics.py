"""Prometheus metrics, one registry per app (so several apps in one process do not collide)."""

from __future__ import annotations

import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["Metrics", "MetricsMiddleware"]

_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "stride_http_requests",
            "HTTP requests by method, route template and status.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "stride_http_request_duration_seconds",
            "Time to answer an HTTP request.",
            ["method", "route"],
            buckets=_BUCKETS,
            registry=self.registry,
        )
        self.decisions = Counter(
            "stride_decisions",
            "New decisions (not idempotent replays) by experiment and arm.",
            ["experiment", "arm"],
            registry=self.registry,
        )
        self.rewards = Counter(
            "stride_rewards",
            "Rewards received by experiment and outcome (stored, unchanged, replaced).",
            ["experiment", "status"],
            registry=self.registry,
        )

        self.prior_refreshes = Counter(
            "stride_prior_refreshes",
            "Prior snapshot refreshes by trigger (manual, schedule) and outcome (created, existing, failed).",
            ["trigger", "outcome"],
            registry=self.registry,
        )
        self.prior_computations = Counter(
            "stride_prior_computations",
            "Prior computations this process ran: a refresh that finds its period's snapshot already "
            "made (by another request or process, also one it waited for) computes nothing.",
            registry=self.registry,
        )
        self.prior_refreshes_running = Gauge(
            "stride_prior_refreshes_running",
            "Prior snapshot refreshes computing in this process now.",
            registry=self.registry,
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts and times every HTTP request by its route template (``unmatched`` for unknown paths)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        # the labelled series by label values (``labels()`` validates and locks on every call)
        self._counts: dict[tuple[str, str, int], Any] = {}
        self._times: dict[tuple[str, str], Any] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope["method"]
            count = self._counts.get((method, template, status))
            if count is None:
                count = self._counts[(method, template, status)] = self.metrics.requests.labels(
                    method, template, str(status)
                )
            timing = self._times.get((method, template))
            if timing is None:
                timing = self._times[(method, template)] = self.metrics.latency.labels(method, template)
            count.inc()
            timing.observe(time.perf_counter() - start)
