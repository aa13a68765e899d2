"""A decision's context in the service (docs/context.md): checking a request's values against the
experiment version's features before anything is written (``context_text``, ``checked``), and the
stored contexts read as a policy's columns (``stored_columns``, the one reader every path uses:
next-arm's fold ``contexts_of``, the evaluation's ``context_grid``, a plan's basis).

A stored context is read under the features of the policy that folds it (the decision's own
version, a later version, or an evaluated candidate): what those features do not accept is read as
missing (``Policy.encode_context(..., strict=False)``)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.bandit import Policy
from app.bandit.config import RegressionOracleConfig
from app.bandit.context import ContextError, encode
from app.repositories.log import PlayerLog
from app.services.errors import Invalid
from app.services.experiments import CompiledVersion

__all__ = ["checked", "context_grid", "context_json", "context_text", "contexts_of", "parsed", "parsed_all",
           "stored_columns", "value_key"]


def parsed(text: str | None) -> dict[str, Any] | None:
    """A stored context's JSON text as its values (None: none sent)."""
    return None if text is None else json.loads(text)


def stored_columns(policy: Policy, values: Mapping[str, Any] | str | None) -> list[float]:
    """A stored context (its values, or their JSON text; None: none sent, every feature missing) as
    ``policy``'s columns, what its features do not accept read as missing."""
    if isinstance(values, str):
        values = parsed(values)
    return policy.encode_context(None if values is None else dict(values), strict=False)


def contexts_of(compiled: CompiledVersion, log: PlayerLog) -> list[list[float]]:
    """Each logged decision's context as the version's columns (``stored_columns``)."""
    policy = compiled.policy
    if not log.contexts:
        return [policy.encode_context(None)] * len(log)
    return [stored_columns(policy, text) for text in log.contexts]


def parsed_all(texts: Iterable[str]) -> list[dict[str, Any]]:
    """Stored contexts' JSON texts (none None) as their values, parsed in one call."""
    texts = list(texts)
    return [v or {} for v in json.loads("[" + ",".join(texts) + "]")] if texts else []


def value_key(value: Any) -> tuple[type, Any]:
    """A hashable key of a stored value that tells ``True`` from ``1`` and ``1.0``."""
    return type(value), value if value is None or isinstance(value, bool | int | float | str) else repr(value)


def context_grid(policy: Policy, texts: Sequence[str | None], row: npt.NDArray[np.int64],
                 col: npt.NDArray[np.int64], shape: tuple[int, int]) -> npt.NDArray[np.float64]:
    """The stored contexts ``texts`` of the decisions at (``row``, ``col``) as ``policy``'s columns
    in an array ``shape + (c,)`` (positions without a decision: every feature missing).

    ``stored_columns`` of each text, computed feature by feature: ``encode``'s columns are the
    concatenation of each feature's own (``app.bandit.context``), so each distinct value of each
    feature is encoded once (``encode([feature], ..., strict=False)``) and each distinct text
    parsed once (tests/service/test_context_study.py pins the equality)."""
    missing = policy.encode_context(None)
    out = np.tile(np.array(missing, dtype=np.float64), (*shape, 1))
    if not texts:
        return out
    oracle = policy.config.oracle
    features = oracle.context if isinstance(oracle, RegressionOracleConfig) else ()
    distinct = list(dict.fromkeys(t for t in texts if t is not None))
    caches: list[dict[tuple[type, Any], list[float]]] = [{} for _ in features]
    columns: dict[str | None, list[float]] = {None: missing}
    for text, values in zip(distinct, parsed_all(distinct), strict=True):
        cols: list[float] = []
        for f, cache in zip(features, caches, strict=True):
            v = values.get(f.name)
            key = value_key(v)
            own = cache.get(key)
            if own is None:
                own = cache[key] = encode([f], {} if v is None else {f.name: v}, strict=False)
            cols.extend(own)
        columns[text] = cols
    out[row, col] = np.array([columns[t] for t in texts], dtype=np.float64).reshape(len(texts), len(missing))
    return out


def context_json(values: Mapping[str, Any]) -> str:
    """The JSON text a decision's context values are stored as."""
    return json.dumps(dict(values), sort_keys=True, allow_nan=False)


def checked(compiled: CompiledVersion, context: Mapping[str, Any] | None, **where: Any) -> dict[str, Any] | None:
    """A request's context checked against the version's features, before anything is written:
    the values kept (the declared features with a value), None for no context; 422
    invalid_context (``feature``, ``reason``, and ``where``'s fields, e.g. the plan's date) for an
    unknown feature, a wrong type or a value out of range."""
    if context is None:
        return None
    try:
        compiled.policy.encode_context(dict(context))
    except ContextError as e:
        at = "".join(f" ({k} {v})" for k, v in where.items())
        raise Invalid(f"{e}{at}", code="invalid_context", feature=e.feature, reason=e.reason, **where) from None
    return {k: v for k, v in context.items() if v is not None}


def context_text(compiled: CompiledVersion, context: dict[str, Any] | None) -> tuple[dict[str, Any] | None, str | None]:
    """A request's context checked (``checked``): (the values kept, their JSON text to store),
    (None, None) for no context."""
    kept = checked(compiled, context)
    return (None, None) if kept is None else (kept, context_json(kept))
