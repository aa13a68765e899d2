"""Dependencies: the request's transaction with the caller's key, shared state; Annotated aliases.

One transaction per request, run as one unit: ``RequestTx.client(work)`` /
``RequestTx.admin(work)`` run BEGIN (``BEGIN IMMEDIATE`` and the in-process write lock on
SQLite), the key lookup, ``work(session, ...)`` (a service call, which only flushes) and COMMIT,
before the route returns. Where the unit runs: PostgreSQL, on the event loop over psycopg's
asyncio driver (``Database.run``; or in one threadpool call with ``STRIDE_DB_ASYNC=false``);
SQLite, client calls on the event loop, admin calls in one threadpool call. So the commit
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
from fastapi.security.utils import get_authorization_scheme_param
from sqlalchemy import Connection
from starlette.concurrency import run_in_threadpool

from app.db import Database
from app.metrics import Metrics
from app.services import keys as keys_service
from app.services.dates import DateRule
from app.services.errors import Forbidden, Unauthorized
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
    """The request's unit of work: authenticate, run one service call, commit; all or nothing."""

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
    ) -> None:
        self.db, self.settings, self.write, self.token, self.clock = db, settings, write, token, clock
        # shared state, so routes need no more dependencies
        self.versions, self.metrics, self.principals = versions, metrics, principals
        self.priors = priors if priors is not None else PriorCache()

    def _principal(self, session: Connection) -> keys_service.Principal:
        if not self.token:
            raise Unauthorized("send Authorization: Bearer <key>", code="unauthorized")
        cached = self.principals.get(self.token)
        if cached is not None:
            return cached
        env_key = self.settings.admin_key.get_secret_value() if self.settings.admin_key else None
        principal = keys_service.authenticate(session, self.token, env_key)
        self.principals.put(self.token, principal)
        return principal

    def _admin_principal(self, session: Connection) -> keys_service.Principal:
        p = self._principal(session)
        if p.role != "admin":
            raise Forbidden("this endpoint needs the admin key", code="admin_key_required")
        return p

    def _admin_work(self, session: Connection, work: Callable[[Connection], T]) -> T:
        self._admin_principal(session)
        return work(session)

    def _client_work(self, session: Connection, work: Callable[[Connection, ClientScope], T]) -> T:
        p = self._principal(session)
        if p.role != "client" or p.experiment_id is None or p.current_version is None or p.dates is None:
            raise Forbidden(
                "/players/... needs a client key (it names the experiment); "
                "issue one with POST /experiments/{id}/keys",
                code="client_key_required",
            )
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

    async def admin(self, work: Callable[[Connection], T]) -> T:
        return await self.admin_as(lambda session, _: work(session))

    async def admin_as(self, work: Callable[[Connection, keys_service.Principal], T]) -> T:
        """``admin`` for work that needs to know which admin key asks (e.g. for an audit record)."""
        # SQLite: in a worker thread (admin calls are rare and may hash keys).
        result = await self._run(lambda s: work(s, self._admin_principal(s)), sqlite_on_loop=False)
        if self.write:  # a key revoked, an experiment changed: cached principals are stale
            self.principals.clear()
        return result

    async def admin_read(self, work: Callable[[Connection], T]) -> T:
        """``admin`` for a long read: a read transaction on the blocking engine in a worker thread
        (on either backend), so that reading and converting many rows never holds the event loop."""

        def unit() -> T:
            with self.db.transaction(write=False) as session:
                return self._admin_work(session, work)

        return await run_in_threadpool(unit)

    async def client(self, work: Callable[[Connection, ClientScope], T]) -> T:
        return await self._run(lambda session: self._client_work(session, work), sqlite_on_loop=True)

    async def authorize(self, role: str) -> None:
        """Only the key check of ``admin`` / ``client`` (401 / 403), in a read transaction."""
        check = self._admin_work if role == "admin" else self._client_work
        await self._run(lambda session: check(session, lambda *_: None), sqlite_on_loop=False)


# The key each part of the API needs (the routers' prefixes); the probes need none.
_ROLE_BY_PREFIX = (("/players", "client"), ("/experiments", "admin"))


async def authorize_invalid_request(request: Request) -> None:
    """For a request that failed validation: raise the 401 / 403 its endpoint would have raised.

    FastAPI validates parameters and bodies before the endpoint runs, and the key is checked in
    the endpoint's unit of work, so without this a caller without a valid key would learn how
    its request is invalid (422) before being told it may not ask (401). Only error responses
    pay for it: a cached key costs nothing, an unknown one a read transaction.
    """
    path = request.url.path
    role = next((r for prefix, r in _ROLE_BY_PREFIX if path == prefix or path.startswith(prefix + "/")), None)
    if role is None:
        return
    tx = await get_tx(request)
    tx.write = False  # a key lookup only (no write lock on SQLite)
    await tx.authorize(role)


async def get_tx(request: Request) -> RequestTx:
    # The bearer token parsed as fastapi.security.HTTPBearer does, without the cost of its
    # sub-dependency; the security scheme is added to the OpenAPI document by
    # app.api.problems.install_problem_openapi.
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
