"""Dependencies: the request's transaction, the caller's key, shared state; as Annotated aliases."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from app.db import Database
from app.metrics import Metrics
from app.services import keys as keys_service
from app.services.errors import Forbidden, Unauthorized
from app.services.experiments import VersionCache
from app.settings import Settings

__all__ = [
    "AdminDep",
    "ClientDep",
    "MetricsDep",
    "SessionDep",
    "SettingsDep",
    "VersionsDep",
]

_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_bearer = HTTPBearer(auto_error=False, description="Authorization: Bearer <admin or client key>")


def get_session(request: Request) -> Iterator[Session]:
    """One transaction per request, committed here (and only here) before the response is sent."""
    db: Database = request.app.state.db
    with db.transaction(write=request.method not in _SAFE_METHODS) as session:
        yield session


# scope="function": the commit happens before the response is sent, so a client never sees a
# decision that is not durable yet (and a failing commit is answered with a 500, not hidden).
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings  # type: ignore[no-any-return]


def get_versions(request: Request) -> VersionCache:
    return request.app.state.versions  # type: ignore[no-any-return]


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics  # type: ignore[no-any-return]


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]
VersionsDep = Annotated[VersionCache, Depends(get_versions)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]


def get_principal(
    session: SessionDep,
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> keys_service.Principal:
    if credentials is None or not credentials.credentials:
        raise Unauthorized("send Authorization: Bearer <key>", code="unauthorized")
    env_key = settings.admin_key.get_secret_value() if settings.admin_key else None
    return keys_service.authenticate(session, credentials.credentials, env_key)


PrincipalDep = Annotated[keys_service.Principal, Depends(get_principal)]


def require_admin(principal: PrincipalDep) -> keys_service.Principal:
    if principal.role != "admin":
        raise Forbidden("this endpoint needs the admin key", code="admin_key_required")
    return principal


def require_client(principal: PrincipalDep) -> int:
    """The experiment the client key belongs to (every /players/... call is scoped to it)."""
    if principal.role != "client" or principal.experiment_id is None:
        raise Forbidden(
            "/players/... needs a client key (it names the experiment); issue one with POST /experiments/{id}/keys",
            code="client_key_required",
        )
    return principal.experiment_id


AdminDep = Annotated[keys_service.Principal, Depends(require_admin)]
ClientDep = Annotated[int, Depends(require_client)]
