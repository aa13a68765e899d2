"""Schemathesis hooks (loaded with SCHEMATHESIS_HOOKS=sim.harness.st_hooks): every error
answer must be an RFC 9457 problem (application/problem+json, its status, a string code); with
a read-only key, no write may succeed (``no_write_succeeds``)."""

from __future__ import annotations

import json

import schemathesis


def _header(headers: object, name: str) -> str:
    value = headers.get(name) or headers.get(name.title()) or ""  # type: ignore[attr-defined]
    return value[0] if isinstance(value, list) and value else str(value)


@schemathesis.check
def problem_json_errors(ctx: object, response: object, case: object) -> None:
    status = response.status_code  # type: ignore[attr-defined]
    if status < 400:
        return None
    ctype = _header(response.headers, "content-type")  # type: ignore[attr-defined]
    if not ctype.startswith("application/problem+json"):
        raise AssertionError(f"{status} answered with content-type {ctype!r}, not application/problem+json")
    body = json.loads(response.content)  # type: ignore[attr-defined]
    if not isinstance(body, dict) or body.get("status") != status or not isinstance(body.get("code"), str):
        raise AssertionError(f"{status} problem body lacks status/code: {str(body)[:200]}")
    return None


_READS = frozenset({"GET", "HEAD", "OPTIONS"})


@schemathesis.check
def no_write_succeeds(ctx: object, response: object, case: object) -> None:
    """For a read-only key (analyst): every write (POST, PATCH, PUT, DELETE; not the evaluation,
    a POST that writes nothing) is refused."""
    method = str(case.method).upper()  # type: ignore[attr-defined]
    status = response.status_code  # type: ignore[attr-defined]
    path = str(case.path)  # type: ignore[attr-defined]
    if method not in _READS and not path.endswith("/evaluate") and 200 <= status < 300:
        raise AssertionError(f"{method} {path} answered {status} to a read-only key")
    return None
