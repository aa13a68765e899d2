"""RFC 9457 problem details for every error, with a stable ``code``; never a stack trace, never an
echo of the input (FastAPI's default validation handler crashes on NaN and echoes input)."""

from __future__ import annotations

import logging
import math
from collections.abc import Awaitable, Callable, Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import JSONResponse

from app.schemas.problems import Problem, ValidationIssue
from app.services.errors import (
    ComputationFailed,
    Conflict,
    Forbidden,
    Invalid,
    NotFound,
    ServiceError,
    TooLarge,
    Unauthorized,
    Unavailable,
)

__all__ = [
    "PROBLEM_RESPONSES",
    "ProblemResponse",
    "install_problem_handlers",
    "install_problem_openapi",
    "problem",
    "problem_responses",
]

log = logging.getLogger("stride.api")

MEDIA_TYPE = "application/problem+json"

_STATUS = {ComputationFailed: 500, NotFound: 404, Conflict: 409, Invalid: 422, TooLarge: 413, Unauthorized: 401, Forbidden: 403,
           Unavailable: 503}
_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "payload_too_large",
    415: "unsupported_media_type",
}


class ProblemResponse(JSONResponse):
    media_type = MEDIA_TYPE


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def problem(
    request: Request | None,
    status: int,
    code: str,
    detail: str | None = None,
    *,
    title: str | None = None,
    headers: Mapping[str, str] | None = None,
    errors: list[ValidationIssue] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> ProblemResponse:
    body = Problem(
        type=f"urn:stride:problem:{code}",
        title=title or HTTPStatus(status).phrase,
        status=status,
        detail=detail,
        instance=request.url.path if request is not None else None,
        code=code,
        errors=errors,
    ).as_dict()
    if extra:
        body.update({k: _finite(v) for k, v in extra.items() if k not in body})
    return ProblemResponse(body, status_code=status, headers=dict(headers or {}))


def _service_error(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, ServiceError)
    status = next((s for cls, s in _STATUS.items() if isinstance(exc, cls)), 400)
    headers = {"WWW-Authenticate": "Bearer"} if status == 401 else {"Retry-After": "1"} if status == 503 else None
    return problem(request, status, exc.code, exc.detail, title=exc.title, headers=headers, extra=exc.extra)


def _issue(err: Mapping[str, Any]) -> ValidationIssue:
    loc = [p if isinstance(p, int | str) else str(p) for p in err.get("loc", ())]
    msg = str(err.get("msg", "invalid"))
    ctx = err.get("ctx") or {}
    if err.get("type") == "json_invalid" and isinstance(ctx.get("error"), str):
        msg = f"{msg}: {ctx['error']}"
    return ValidationIssue(loc=loc, msg=msg, type=str(err.get("type", "value_error")))


def validation_problem(request: Request, errors: list[Mapping[str, Any]]) -> ProblemResponse:
    issues = [_issue(e) for e in errors]
    malformed = any(i.type == "json_invalid" for i in issues)
    where = "; ".join(f"{'.'.join(str(p) for p in i.loc)}: {i.msg}" for i in issues[:5])
    return problem(
        request,
        422,
        "malformed_json" if malformed else "validation_error",
        f"The request is invalid: {where}" if where else "The request is invalid",
        title="Malformed JSON" if malformed else "Validation error",
        errors=issues,
    )


def _validation_error_handler(
    authorize: Callable[[Request], Awaitable[None]] | None,
) -> Callable[[Request, Exception], Awaitable[ProblemResponse]]:
    async def handler(request: Request, exc: Exception) -> ProblemResponse:
        assert isinstance(exc, RequestValidationError)
        if authorize is not None:
            try:  # 401 / 403 come before 422: no key, no word on what is wrong with the request
                await authorize(request)
            except ServiceError as denied:
                return _service_error(request, denied)
            except DBAPIError as db_error:  # the key lookup could not run: 503, as for any request
                return _database_error(request, db_error)
        return validation_problem(request, list(exc.errors()))

    return handler


def _http_error(request: Request, exc: Exception) -> ProblemResponse:
    assert isinstance(exc, StarletteHTTPException)
    status = exc.status_code
    code = _HTTP_CODES.get(status, "http_error")
    detail = exc.detail if isinstance(exc.detail, str) else None
    if status == 400 and detail == "There was an error parsing the body":
        # A body that is not even text (e.g. invalid UTF-8): malformed JSON like any other.
        return problem(request, 422, "malformed_json", "The request body is not valid JSON text.",
                       title="Malformed JSON")
    if status == 404 and detail == "Not Found":
        detail = f"no route {request.method} {request.url.path}"
        code = "route_not_found"
    return problem(request, status, code, detail, headers=exc.headers)


def _database_error(request: Request, exc: Exception) -> ProblemResponse:
    """The database is unreachable (down, restarting, refusing connections) or busy: 503, retryable.
    Other database errors (constraint violations, bugs) stay 500."""
    assert isinstance(exc, DBAPIError)
    if not (isinstance(exc, OperationalError | InterfaceError) or exc.connection_invalidated):
        return _unexpected(request, exc)
    log.warning("database unavailable on %s %s: %s", request.method, request.url.path, type(exc.orig).__name__)
    return problem(
        request, 503, "database_unavailable", "The database is unavailable; retry shortly.",
        title="Service unavailable", headers={"Retry-After": "1"},
    )


def _unexpected(request: Request, exc: Exception) -> ProblemResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem(request, 500, "internal_error", "An unexpected error occurred; it was logged.")


def install_problem_handlers(
    app: FastAPI, authorize: Callable[[Request], Awaitable[None]] | None = None
) -> None:
    """``authorize(request)``: raises the request's 401 / 403 (a ServiceError), run before a 422."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error_handler(authorize))
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(DBAPIError, _database_error)
    app.add_exception_handler(Exception, _unexpected)


def problem_responses(*statuses: int, described: Mapping[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for the given error statuses; ``described`` replaces the
    generic description of some of them with the endpoint's own."""
    descriptions = {
        401: "Missing, unknown, revoked or expired API key (codes: unauthorized, invalid_key, revoked_key, "
        "expired_key).",
        403: "The key's role cannot use this endpoint (code: role_forbidden; the x-roles of the operation "
        "lists the roles it accepts).",
        404: "Not found, or belongs to another experiment than the key's.",
        409: "Conflict with the stored state.",
        413: "Request body too large (code: payload_too_large), or an evaluation over more "
        "decisions than STRIDE_EVALUATE_MAX_DECISIONS (code: evaluation_too_large).",
        422: "Invalid request (codes: validation_error, malformed_json, ...).",
        500: "A computation failed on its numbers (code: prior_computation_failed); nothing was stored.",
        503: "The database is unavailable (code: database_unavailable); retry after Retry-After seconds.",
    }
    return {
        s: {
            "model": Problem,
            "description": (described or {}).get(s) or descriptions.get(s, HTTPStatus(s).phrase),
            "content": {MEDIA_TYPE: {}},
        }
        for s in statuses
    }


PROBLEM_RESPONSES = problem_responses(401, 422)


SECURITY_SCHEME = "HTTPBearer"


def install_problem_openapi(app: FastAPI) -> None:
    """Describe error bodies as ``application/problem+json`` (the media type they are sent with),
    and the bearer key on every endpoint that takes one (see ``app.api.deps.get_tx``)."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = base()
        ref = "#/components/schemas/Problem"
        doc.setdefault("components", {}).setdefault("securitySchemes", {})[SECURITY_SCHEME] = {
            "type": "http",
            "scheme": "bearer",
            "description": "Authorization: Bearer <key> (roles admin, manager, analyst, client)",
        }
        for ops in doc.get("paths", {}).values():
            for op in ops.values():
                if "401" in op.get("responses", {}):  # every endpoint that takes a key documents 401
                    op["security"] = [{SECURITY_SCHEME: []}]
                for code, resp in op.get("responses", {}).items():
                    content = resp.get("content", {})
                    if MEDIA_TYPE in content or (code == "422" and "application/json" in content):
                        resp["content"] = {MEDIA_TYPE: {"schema": {"$ref": ref}}}
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]
