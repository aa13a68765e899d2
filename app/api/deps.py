"""Dependencies: the request's transaction with the caller's key, shared state; Annotated aliases.

One transaction per request, run as one unit: ``RequestTx.client(work)`` /
``RequestTx.run(work)`` run BEGIN (``BEGIN IMMEDIATE`` and the in-process write lock on
SQLite), the key lookup, ``work(session, ...)`` (a service call, which only flushes) and COMMIT,
before the route returns. Where the unit runs: PostgreSQL, on the event loop over psycopg's
asyncio driver (``Database.run``; or in one threadpool call with ``STRIDE_DB_ASYNC=false``);
SQLite, client calls on the event loop, the other roles' calls in one threadpool call. So the commit
precedes the response, and the SQLite write lock is never held across event-loop turns: held
across several threadpool hops (separate dependencies and route), it would serialise requests
behind event-loop latency (docs/benchmarks.md).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, TypeVar

from fastapi import Depends, Request
from fastapi.routing import APIRoute
from fastapi.security.utils import get_authorization_scheme_param
from sqlalchemy import Connection
from starlette.concurrency import run_in_threadpool

from app.api.roles import ENDPOINT_ROLES
from app.db import Database
from app.metrics import Metrics
from app.services import keys as keys_service
from app.services.dates import DateRule
from app.services.errors import Forbidden, NotFound, Unauthorized
from app.services.experiments import VersionCache
from app.services.priors import PriorCache
from app.settings import Settings

__all__ = [
    "ClientScope",
    "Clock",
    "MetricsDep",
    "RequestTx",
    "SettingsDep",
    "TxDep",
    "VersionsDep",
    "authorize_invalid_request",
]

T = TypeVar("T")

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

Clock = Callable[[], dt.datetime]  # now, timezone-aware (app.state.clock; tests pass their own)


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


@dataclass(frozen=True)
class ClientScope:
    """The client key's experiment (it scopes every /players/... call), its current version and
    its date rule."""

    experiment_id: int
    current_version: int
    dates: DateRule


class RequestTx:
    """The request's unit of work: authenticate, check the key's role for the endpoint
    (app.api.roles) and its experiment, run one service call, commit; all or nothing."""

    def __init__(
        self,
        db: Database,
        settings: Settings,
        versions: VersionCache,
        metrics: Metrics,
        principals: keys_service.PrincipalCache,
        write: bool,
        token: str | None,
        clock: Clock = utc_now,
        priors: PriorCache | None = None,
        operation: str | None = None,
        experiment_id: int | None = None,
    ) -> None:
        self.db, self.settings, self.write, self.token, self.clock = db, settings, write, token, clock
        # the endpoint (its operationId: app.api.roles) and the experiment its path names
        self.operation, self.experiment_id = operation, experiment_id
        # shared state, so routes need no more dependencies
        self.versions, self.metrics, self.principals = versions, metrics, principals
        self.priors = priors if priors is not None else PriorCache()

    def _principal(self, session: Connection) -> keys_service.Principal:
        if not self.token:
            raise Unauthorized("send Authorization: Bearer <key>", code="unauthorized")
        cached = self.principals.get(self.token)
        if cached is not None:
            keys_service.check_expiry(cached.expires_at, self.clock())
            return cached
        env_key = self.settings.admin_key.get_secret_value() if self.settings.admin_key else None
        principal = keys_service.authenticate(session, self.token, env_key, self.clock())
        self.principals.put(self.token, principal)
        return principal

    def _allowed(self, session: Connection) -> keys_service.Principal:
        """The caller's principal if its role may call this endpoint (app.api.roles) and, for a
        key of one experiment, the path names that experiment: 403 role_forbidden, else 404
        experiment_not_found exactly as for an experiment that does not exist."""
        p = self._principal(session)
        roles = ENDPOINT_ROLES.get(self.operation or "", ())
        if p.role not in roles:
            raise Forbidden(
                f"this endpoint does not accept {p.role} keys (it accepts: {', '.join(roles) or 'none'})",
                code="role_forbidden",
            )
        if self.experiment_id is not None and p.experiment_id is not None and p.experiment_id != self.experiment_id:
            raise NotFound(f"no experiment {self.experiment_id}", code="experiment_not_found")
        return p

    def _client_work(self, session: Connection, work: Callable[[Connection, ClientScope], T]) -> T:
        p = self._allowed(session)
        if p.experiment_id is None or p.current_version is None or p.dates is None:  # never: a client key's scope
            raise Forbidden("this key belongs to no experiment", code="role_forbidden")
        return work(session, ClientScope(p.experiment_id, p.current_version, p.dates))

    def _in_transaction(self, unit: Callable[[Connection], T]) -> T:
        with self.db.transaction(write=self.write) as session:
            return unit(session)

    async def _run(self, unit: Callable[[Connection], T], sqlite_on_loop: bool) -> T:
        if self.db.async_engine is not None:
            # PostgreSQL (STRIDE_DB_ASYNC): on the event loop, awaiting psycopg's asyncio driver.
            return await self.db.run(unit)
        if self.db.is_sqlite and sqlite_on_loop:
            # SQLite runs in-process and its write transactions are serialised anyway: running
            # the (sub-millisecond) unit of work on the event loop saves the thread hand-offs and
            # the GIL contention between the loop and the worker holding the write lock
            # (a lower p99 at the same CPU per request: docs/benchmarks.md).
            return self._in_transaction(unit)
        return await run_in_threadpool(self._in_transaction, unit)

    async def run(self, work: Callable[[Connection], T]) -> T:
        """The endpoint's unit of work for a key its role allows (manager, analyst, admin)."""
        return await self.run_as(lambda session, _: work(session))

    async def run_as(self, work: Callable[[Connection, keys_service.Principal], T]) -> T:
        """``run`` for work that needs to know which key asks (its scope, its audit row)."""
        # SQLite: in a worker thread (these calls are rare and may hash keys).
        result = await self._run(lambda s: work(s, self._allowed(s)), sqlite_on_loop=False)
        if self.write:  # a key revoked, an experiment changed: cached principals are stale
            self.principals.clear()
        return result

    async def read(self, work: Callable[[Connection], T]) -> T:
        """``run`` for a long read: a read transaction on the blocking engine in a worker thread
        (on either backend), so that reading and converting many rows never holds the event loop."""

        def unit() -> T:
            with self.db.transaction(write=False) as session:
                self._allowed(session)
                return work(session)

        return await run_in_threadpool(unit)

    async def client(self, work: Callable[[Connection, ClientScope], T]) -> T:
        return await self._run(lambda session: self._client_work(session, work), sqlite_on_loop=True)

    async def authorize(self) -> keys_service.Principal:
        """Only the key check (401 / 403 / 404 of another experiment), in a read transaction."""
        return await self._run(self._allowed, sqlite_on_loop=False)


def _route_name(request: Request) -> str | None:
    route = request.scope.get("route")
    return route.name if isinstance(route, APIRoute) else None


def _path_experiment(request: Request) -> int | None:
    raw = request.path_params.get("experiment_id")
    try:
        return int(raw) if raw is not None else None
    except ValueError:
        return None  # not an id: the request is a 422 anyway


async def authorize_invalid_request(request: Request) -> None:
    """For a request that failed validation: raise the 401 / 403 its endpoint would have raised.

    FastAPI validates parameters and bodies before the endpoint runs, and the key is checked in
    the endpoint's unit of work, so without this a caller without a valid key would learn how
    its request is invalid (422) before being told it may not ask (401). Only error responses
    pay for it: a cached key costs nothing, an unknown one a read transaction. Endpoints that
    take no key (not in app.api.roles) answer their 422.
    """
    if _route_name(request) not in ENDPOINT_ROLES:
        return
    tx = await get_tx(request)
    tx.write = False  # a key lookup only (no write lock on SQLite)
    await tx.authorize()


async def get_tx(request: Request) -> RequestTx:
    # The bearer token parsed as fastapi.security.HTTPBearer does, without the cost of its
    # sub-dependency; the security scheme is added to the OpenAPI document by
    # app.api.problems.install_problem_openapi. The endpoint (its roles) and the experiment of
    # its path come from the matched route.
    scheme, token = get_authorization_scheme_param(request.headers.get("authorization"))
    state = request.app.state
    return RequestTx(
        state.db,
        state.settings,
        state.versions,
        state.metrics,
        state.principals,
        request.method not in _SAFE_METHODS,
        token if scheme.lower() == "bearer" and token else None,
        state.clock,
        state.priors,
        _route_name(request),
        _path_experiment(request),
    )


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings  # type: ignore[no-any-return]


async def get_versions(request: Request) -> VersionCache:
    return request.app.state.versions  # type: ignore[no-any-return]


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics  # type: ignore[no-any-return]


TxDep = Annotated[RequestTx, Depends(get_tx)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
VersionsDep = Annotated[VersionCache, Depends(get_versions)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
