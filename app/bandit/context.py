"""The day's context: validating a decision's context values against the experiment's declared
features (``ContextFeature``) and encoding them as the regression oracle's context columns.

Columns, feature by feature in declaration order: a numeric feature is its value; a binary one
1.0 (true) or 0.0 (false); a categorical one a 0/1 column per level but the first. A feature whose
``missing`` is ``"indicator"`` adds one more column, 1.0 when the value is not given (its other
columns then 0.0); otherwise a value not given is the declared default. docs/context.md.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Mapping, Sequence
from typing import Any

from app.bandit.config import ContextFeature

__all__ = ["ContextError", "column_names", "encode", "validate", "value_columns"]


class ContextError(ValueError):
    """A context value the experiment's features do not accept: ``feature`` names it (or the
    unknown key), ``reason`` is "unknown", "type" or "range"."""

    def __init__(self, feature: str, reason: str, message: str) -> None:
        super().__init__(message)
        self.feature = feature
        self.reason = reason


def _indicator(f: ContextFeature) -> bool:
    return isinstance(f.missing, str) and f.missing == "indicator"


def _width(f: ContextFeature) -> int:
    """The number of value columns (the missing indicator left out)."""
    return len(f.levels) - 1 if f.levels is not None else 1


def column_names(features: Sequence[ContextFeature]) -> list[str]:
    """The encoded columns' names: ``name``, ``name=level``, ``name:missing``."""
    out: list[str] = []
    for f in features:
        out.extend([f"{f.name}={lv}" for lv in f.levels[1:]] if f.levels is not None else [f.name])
        if _indicator(f):
            out.append(f"{f.name}:missing")
    return out


def value_columns(features: Sequence[ContextFeature], name: str) -> list[int]:
    """Indices of the value columns (not the missing indicator) of feature ``name``."""
    at = 0
    for f in features:
        if f.name == name:
            return list(range(at, at + _width(f)))
        at += _width(f) + _indicator(f)
    raise KeyError(name)


def validate(features: Sequence[ContextFeature], values: Mapping[str, Any]) -> dict[str, Any]:
    """The context ``values`` (JSON-like: numbers, bools, strings, None for "not given") checked
    against the features; returns them with only the declared keys. Raises ``ContextError``."""
    known = {f.name: f for f in features}
    for key in values:
        if key not in known:
            raise ContextError(str(key), "unknown", f"unknown context feature {key!r}")
    out: dict[str, Any] = {}
    for name, f in known.items():
        v = values.get(name)
        if v is None:
            continue
        if f.kind == "numeric":
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ContextError(name, "type", f"context feature {name!r} must be a finite number")
            assert f.low is not None and f.high is not None
            if not f.low <= v <= f.high:
                raise ContextError(name, "range", f"context feature {name!r} must lie within [{f.low:g}, {f.high:g}]")
        elif f.kind == "binary":
            if not isinstance(v, bool):
                raise ContextError(name, "type", f"context feature {name!r} must be true or false")
        else:
            assert f.levels is not None
            if not isinstance(v, str):
                raise ContextError(name, "type", f"context feature {name!r} must be a string (one of its levels)")
            if v not in f.levels:
                raise ContextError(name, "range", f"context feature {name!r} must be one of {list(f.levels)}")
        out[name] = v
    return out


def lenient(features: Sequence[ContextFeature], values: Mapping[str, Any]) -> dict[str, Any]:
    """``values`` with what the features do not accept left out (an unknown key, a value of the
    wrong type or out of range: missing), for a context stored under another version's features."""
    out: dict[str, Any] = {}
    for f in features:
        if values.get(f.name) is not None:
            with contextlib.suppress(ContextError):
                out.update(validate([f], {f.name: values[f.name]}))
    return out


def encode(features: Sequence[ContextFeature], values: Mapping[str, Any], strict: bool = True) -> list[float]:
    """The context columns of one decision (``values`` validated first, raising ``ContextError``;
    ``strict=False``: ``lenient``'s values instead; see the module)."""
    values = validate(features, values) if strict else lenient(features, values)
    out: list[float] = []
    for f in features:
        v = values.get(f.name)
        missing = v is None
        if missing and not _indicator(f):
            v, missing = f.missing, False
        if f.levels is not None:
            out.extend(0.0 if missing else float(v == lv) for lv in f.levels[1:])
        elif f.kind == "binary":
            out.append(0.0 if missing else float(bool(v)))
        else:
            out.append(0.0 if missing else float(v))  # type: ignore[arg-type]
        if _indicator(f):
            out.append(1.0 if missing else 0.0)
    return out
