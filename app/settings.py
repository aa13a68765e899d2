"""Typed settings from the environment (prefix ``STRIDE_``), validated once, failing fast."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "get_settings"]


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STRIDE_", extra="ignore", frozen=True)

    database_url: str = Field(
        default="sqlite:///./data/stride.db",
        description="SQLAlchemy URL: sqlite:///path (embedded default) or postgresql+psycopg://...",
    )
    admin_key: SecretStr | None = Field(
        default=None, description="Admin key accepted besides admin keys stored by `python -m app.cli`."
    )
    sqlite_synchronous: Literal["NORMAL", "FULL"] = Field(
        default="NORMAL",
        description="NORMAL survives process crashes; FULL also survives power loss (slower).",
    )
    sqlite_busy_timeout_ms: int = Field(default=30_000, ge=0)
    sqlite_checkpoint_s: float = Field(
        default=1.0,
        ge=0.0,
        le=3600.0,
        description="Checkpoint the SQLite WAL from a background thread every this many seconds "
        "(0: SQLite's automatic checkpoints, which run inside a request's COMMIT).",
    )
    db_pool_size: int = Field(default=20, ge=1, le=1000)
    db_max_overflow: int = Field(default=10, ge=0, le=1000)
    db_pre_ping: bool = Field(
        default=False,
        description="PostgreSQL: test each pooled connection with a round trip before using it. Off "
        "by default (it is one more round trip on every request): after a database restart the "
        "first request on a stale connection answers 503 database_unavailable (retryable) and the "
        "pool is recycled.",
    )
    db_async: bool = Field(
        default=True,
        description="PostgreSQL: run each request's unit of work on the event loop with psycopg's "
        "asyncio driver (SQLAlchemy's AsyncEngine.run_sync), not in a worker thread with the "
        "blocking driver. The service code is the same either way; the event loop saves the "
        "thread hand-offs and the GIL contention (docs/benchmarks.md).",
    )
    migrate_on_startup: bool = Field(default=True, description="Run `alembic upgrade head` at start-up.")
    experiments_file: Path | None = Field(
        default=None, description="JSON or YAML file of experiments created or updated at start-up."
    )
    max_steps: int = Field(default=1_000_000, ge=1, le=2**53, description="Largest accepted step count.")
    max_body_bytes: int = Field(default=64 * 1024, ge=256, description="Largest accepted request body.")
    history_page_max: int = Field(default=500, ge=1, le=10_000)
    evaluate_max_decisions: int = Field(
        default=300_000, ge=0, le=100_000_000,
        description="Largest experiment (decisions) POST /experiments/{id}/evaluate evaluates in one "
        "request; a larger one is refused with 413 (code evaluation_too_large).",
    )
    worker_processes: int = Field(
        default=1, ge=0, le=64,
        validation_alias=AliasChoices("STRIDE_WORKER_PROCESSES", "STRIDE_EVALUATE_WORKERS", "worker_processes"),
        description="Processes that run the CPU-heavy requests, POST /experiments/{id}/evaluate "
        "(reading the log and the estimators) and the population prior's computation (manual and "
        "scheduled refreshes), started on first use, so that their CPU work does not stall the "
        "requests this process serves; work beyond that many waits for one. 0 runs it in worker "
        "threads of the API process. (STRIDE_EVALUATE_WORKERS is the same setting's former name.)",
    )
    export_batch: int = Field(
        default=5_000, ge=1, le=100_000, description="Decisions per database page of the streamed export."
    )
    rate_limit_per_s: float = Field(
        default=0.0, ge=0.0, description="Requests a second per API key (token bucket); 0 turns it off."
    )
    rate_limit_burst: int = Field(default=50, ge=1, le=1_000_000, description="Token bucket depth per API key.")
    max_inflight: int = Field(
        default=128, ge=1, le=100_000, description="Requests handled at once; one more is shed with 503."
    )
    shed_lag_ms: float = Field(
        default=250.0,
        ge=0.0,
        le=60_000.0,
        description="Shed new requests with 503 while the event loop lags more than this (sustained "
        "overload); 0 turns it off.",
    )
    max_queue: int = Field(
        default=64,
        ge=0,
        le=100_000,
        description="Requests take turns on the event loop (one per loop iteration); one that finds "
        "this many others waiting is shed with 503 at once, before any work of its own (0 turns "
        "turns and the bound off).",
    )
    max_queue_wait_ms: float = Field(
        default=0.0,
        ge=0.0,
        le=60_000.0,
        description="A request that waited longer than this for its turn on the event loop is shed "
        "with 503 instead of processed; 0 turns it off.",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        default="INFO",
        description="Level of the service's own log (the `stride` loggers: experiments applied at "
        "start-up, prior refreshes, database and unexpected errors), written to standard error "
        "unless the process's logging is configured otherwise (e.g. uvicorn --log-config with a "
        "root handler).",
    )
    opentelemetry: bool = Field(
        default=False,
        description="FastAPI's native OpenTelemetry spans, metrics and logs (for a deployment that "
        "configures an OpenTelemetry SDK and exporter). Off by default: without an SDK they record "
        "nothing and cost a measurable share of a request; /metrics (Prometheus) is always on.",
    )
    auth_cache_seconds: float = Field(
        default=1.0,
        ge=0.0,
        le=3600.0,
        description="How long a process reuses an authenticated key (0: look it up on every request). "
        "Admin writes clear it in their process; other processes see a revocation or a new "
        "experiment version within this time.",
    )
    max_days_ahead: int = Field(
        default=1,
        ge=0,
        le=3660,
        description="next-arm refuses (422 date_out_of_range) a date more than this many days after "
        "today in UTC, for experiments on the real calendar (1: every time zone's today is accepted). "
        "An experiment's max_days_ahead overrides it.",
    )
    max_days_behind: int = Field(
        default=7,
        ge=0,
        le=3660,
        description="next-arm refuses (422 date_out_of_range) a date more than this many days before "
        "the experiment's creation date (UTC), for experiments on the real calendar. An experiment's "
        "max_days_behind overrides it.",
    )
    recent_history: int = Field(
        default=14, ge=0, le=1000, description="Decisions shown by GET /players/{id}."
    )
    prior_refresh_poll_s: float = Field(
        default=60.0,
        ge=0,
        le=86_400,
        description="How often (seconds) each process looks for experiments whose scheduled prior "
        "refresh (prior_refresh) is due; 0: no scheduled refreshes in this process.",
    )
    data_dir: Path = Field(default=Path("./data"), description="Where the demo admin key file lives.")


@lru_cache
def get_settings() -> Settings:
    return Settings()
