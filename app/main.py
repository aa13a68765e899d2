"""The FastAPI application: ``app.main:app``; ``create_app(settings)`` for tests and tools."""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.telemetry import TelemetryConfig
from starlette.concurrency import run_in_threadpool

from app.api.deps import Clock, authorize_invalid_request, utc_now
from app.api.limits import LimitsMiddleware
from app.api.openapi import install_client_openapi, operation_id
from app.api.problems import install_problem_handlers, install_problem_openapi
from app.api.routes import access, dashboard, experiments, health, players, priors, study, voids
from app.db import Database
from app.db.migrate import upgrade_head
from app.metrics import Metrics, MetricsMiddleware
from app.services import experiments as experiments_service
from app.services.audit import Actor
from app.services.errors import Conflict
from app.services.experiments import VersionCache
from app.services.keys import PrincipalCache
from app.services.priors import PriorCache, PriorScheduler
from app.services.workers import WorkerPool
from app.settings import Settings, get_settings

__all__ = ["app", "configure_logging", "create_app", "document_settings", "telemetry_config"]

log = logging.getLogger("stride")

# Who loaded the experiments of STRIDE_EXPERIMENTS_FILE at startup, in the audit log.
EXPERIMENTS_FILE = Actor("STRIDE_EXPERIMENTS_FILE", "admin")

DESCRIPTION = """
Stride decides, per player and day, which intervention an exergame shows, with a short-horizon
bandit (the core in `app.bandit`), and learns from the day's step count.

* Key roles (each operation lists the roles it accepts under `x-roles`): admin (everything;
  `STRIDE_ADMIN_KEY` or `python -m app.cli create-key`), manager (one experiment: its config, its
  client and analyst keys, voids, prior refreshes), analyst (read only, one experiment or all),
  client (the `/players/...` calls of one experiment). A key of one experiment gets 404 for any
  other, as if it did not exist; a role an endpoint does not accept gets 403 `role_forbidden`.
* Writes made with a key (not the players' own calls) are recorded in the experiment's audit log.
* Errors are RFC 9457 `application/problem+json` with a stable `code`.
"""


def _startup(settings: Settings, db: Database) -> None:
    if settings.migrate_on_startup:
        upgrade_head(settings.database_url)
    if settings.experiments_file is not None:
        for attempt in range(3):
            try:
                with db.transaction() as session:
                    loaded = experiments_service.load_experiments_file(
                        session, settings.experiments_file, dt.datetime.now(dt.UTC), EXPERIMENTS_FILE
                    )
                break
            except Conflict:  # another worker process loaded the same file at the same moment
                if attempt == 2:
                    raise
        for exp, outcome in loaded:
            log.info("experiment %s (id %s) %s, version %s", exp.name, exp.id, outcome, exp.version)


def telemetry_config(enabled: bool) -> TelemetryConfig:
    """FastAPI's native OpenTelemetry instrumentation, all on or all off (STRIDE_OPENTELEMETRY)."""
    return {"tracing": enabled, "metrics": enabled, "logs": enabled, "operation_spans": enabled}


def document_settings(app: FastAPI, settings: Settings) -> None:
    """Put this deployment's configurable maxima into its OpenAPI document, so the document is
    the exact contract: the history page cap (``STRIDE_HISTORY_PAGE_MAX``), the largest step
    count (``STRIDE_MAX_STEPS``), which the routes check against the settings, and next-arm's
    default date window (``STRIDE_MAX_DAYS_AHEAD`` / ``STRIDE_MAX_DAYS_BEHIND``)."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        history = doc["paths"]["/players/{player_id}/history"]["get"]
        for param in history["parameters"]:
            if param["name"] == "limit":
                param["schema"]["maximum"] = settings.history_page_max
        steps = doc["components"]["schemas"]["RewardRequest"]["properties"]["steps"]
        steps["maximum"] = settings.max_steps
        next_arm = doc["paths"]["/players/{player_id}/next-arm"]["post"]
        next_arm["description"] += (
            f" This deployment's defaults: max_days_ahead {settings.max_days_ahead}, "
            f"max_days_behind {settings.max_days_behind}."
        )
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]


def configure_logging(level: str) -> None:
    """The ``stride`` loggers at ``level``, to standard error with time, level and logger name,
    unless logging is configured already (a root handler, as pytest or a --log-config sets, or a
    handler of ours from an earlier app in this process). Under plain uvicorn only uvicorn's own
    loggers have handlers: without this the service's INFO lines would be dropped and its
    warnings printed bare by logging's last-resort handler."""
    log.setLevel(level)
    if log.handlers or logging.getLogger().handlers:
        return
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)


def create_app(settings: Settings | None = None, clock: Clock = utc_now) -> FastAPI:
    """``clock``: the service's now (timezone-aware), for decisions' dates and timestamps."""
    settings = settings or get_settings()
    configure_logging(settings.log_level)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        db = Database(settings.database_url, settings)
        await run_in_threadpool(_startup, settings, db)
        app.state.db = db
        scheduler = None
        if settings.prior_refresh_poll_s > 0:
            scheduler = PriorScheduler(
                db, app.state.versions, clock, settings.prior_refresh_poll_s, app.state.metrics,
                compute=app.state.worker_pool.prior_computer(),
            )
            scheduler.start()
        app.state.prior_scheduler = scheduler
        try:
            yield
        finally:
            if scheduler is not None:
                await scheduler.stop()
            await run_in_threadpool(app.state.worker_pool.shutdown)
            await db.dispose_async()
            db.dispose()

    app = FastAPI(
        title="Stride decision service",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        telemetry=telemetry_config(settings.opentelemetry),
        generate_unique_id_function=operation_id,
    )
    app.state.settings = settings
    app.state.clock = clock
    app.state.versions = VersionCache()
    app.state.priors = PriorCache()
    app.state.worker_pool = WorkerPool(settings)
    app.state.metrics = Metrics()
    app.state.principals = PrincipalCache(settings.auth_cache_seconds)
    install_problem_handlers(app, authorize=authorize_invalid_request)
    install_problem_openapi(app)
    document_settings(app, settings)
    install_client_openapi(app)
    # Body cap (413), load shedding (503) and the per-key rate limit (429 + Retry-After), inside
    # the metrics so that refusals are counted too.
    app.add_middleware(
        LimitsMiddleware,
        max_body_bytes=settings.max_body_bytes,
        max_inflight=settings.max_inflight,
        rate_per_s=settings.rate_limit_per_s,
        burst=settings.rate_limit_burst,
        max_lag_s=settings.shed_lag_ms / 1000,
        max_queue=settings.max_queue,
        max_wait_s=settings.max_queue_wait_ms / 1000,
    )
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    # The hot client routes first: routes are matched in order.
    app.include_router(players.router)
    app.include_router(experiments.router)
    app.include_router(voids.router)
    app.include_router(priors.router)
    app.include_router(study.router)
    app.include_router(access.router)
    app.include_router(health.router)
    app.include_router(dashboard.router)
    return app


app = create_app()
