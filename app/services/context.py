"""A decision's context in the service (docs/context.md): checking a request's values against the
experiment version's features before anything is written (``context_text``), and the logged
decisions' stored contexts as the version's columns (``contexts_of``)."""

from __future__ import annotations

import json
from typing import Any

from app.bandit.context import ContextError
from app.repositories.log import PlayerLog
from app.services.errors import Invalid
from app.services.experiments import CompiledVersion

__all__ = ["context_text", "contexts_of"]


def contexts_of(compiled: CompiledVersion, log: PlayerLog) -> list[list[float]]:
    """Each logged decision's context as the version's columns: its stored values (NULL: every
    feature missing), what this version's features do not accept read as missing."""
    policy = compiled.policy
    if not log.contexts:
        return [policy.encode_context(None)] * len(log)
    return [policy.encode_context(None if text is None else json.loads(text), strict=False) for text in log.contexts]


def context_text(compiled: CompiledVersion, context: dict[str, Any] | None) -> tuple[dict[str, Any] | None, str | None]:
    """A request's context checked against the version's features, before anything is written:
    (the values kept: declared features with a value, and their JSON text to store), (None, None)
    for no context; 422 invalid_context for an unknown feature, a wrong type or a value out of range."""
    if context is None:
        return None, None
    try:
        compiled.policy.encode_context(context)
    except ContextError as e:
        raise Invalid(f"{e}", code="invalid_context", feature=e.feature, reason=e.reason) from None
    kept = {k: v for k, v in context.items() if v is not None}
    return kept, json.dumps(kept, sort_keys=True, allow_nan=False)
