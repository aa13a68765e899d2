"""Domain errors raised by services; the API maps each class to a status and problem details."""

from __future__ import annotations

from typing import Any

__all__ = [
    "ComputationFailed",
    "Conflict",
    "Forbidden",
    "Invalid",
    "NotFound",
    "ServiceError",
    "TooLarge",
    "Unauthorized",
    "Unavailable",
]


class ServiceError(Exception):
    code = "error"
    title = "Error"

    def __init__(
        self, detail: str, *, code: str | None = None, title: str | None = None, **extra: Any
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        if code is not None:
            self.code = code
        if title is not None:
            self.title = title
        self.extra = extra

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuilt with its code, title and fields when it crosses a process boundary (the
        # evaluation workers); the default would call cls(detail) and lose them.
        return (_rebuild, (type(self), self.detail, self.code, self.title, self.extra))


def _rebuild(cls: type[ServiceError], detail: str, code: str, title: str, extra: dict[str, Any]) -> ServiceError:
    return cls(detail, code=code, title=title, **extra)


class NotFound(ServiceError):
    code = "not_found"
    title = "Not found"


class Conflict(ServiceError):
    code = "conflict"
    title = "Conflict"


class Invalid(ServiceError):
    """A request that is well-formed but cannot apply (e.g. removing arms of an experiment)."""

    code = "invalid_request"
    title = "Invalid request"


class TooLarge(ServiceError):
    """The request would need more work than the service does in one request (413)."""

    code = "too_large"
    title = "Too large"


class Unauthorized(ServiceError):
    code = "unauthorized"
    title = "Unauthorized"


class Forbidden(ServiceError):
    code = "forbidden"
    title = "Forbidden"


class ComputationFailed(ServiceError):
    """A computation the request asked for failed on its numbers (500; nothing was stored)."""

    code = "computation_failed"
    title = "Computation failed"


class Unavailable(ServiceError):
    """A part of the service the request needs stopped before answering (503, retryable; nothing
    was stored)."""

    code = "unavailable"
    title = "Service unavailable"
