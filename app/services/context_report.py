"""The study report by context level (docs/context.md, "The report by context level"): per context
feature of the experiment's current version, the decisions of each level, their mean reward and
arm mix.

One SQL aggregate (``repo.context_groups``: per distinct stored context text, each arm's
decisions, rewards, sum and sum of squares of steps), then one pass over the distinct texts: each
is parsed once and each distinct value of a feature is read once under the current features as
next-arm reads a stored context (``app.bandit.context.lenient``: a value they do not accept, or
none, is ``missing``); the groups' totals are summed per level with numpy. Levels: binary
``true`` / ``false``; categorical its levels; numeric ``NUMERIC_BINS`` equal bins of the declared
``[low, high]`` (the last one closed); then ``missing``. The level is the value *sent*, before a
feature's ``missing`` default applies.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from sqlalchemy import Connection

from app.bandit.config import ContextFeature, RegressionOracleConfig
from app.bandit.context import lenient
from app.repositories import study as repo
from app.schemas.study import ContextFeatureReport, ContextLevel
from app.services.context import parsed_all, value_key
from app.services.experiments import CompiledVersion

__all__ = ["MISSING", "NUMERIC_BINS", "context_report", "features_of", "level_names", "level_of"]

MISSING = "missing"
NUMERIC_BINS = 4  # quartiles of the declared range
MeanSe = Callable[[int, float, float], tuple[float | None, float | None]]


def features_of(compiled: CompiledVersion) -> tuple[ContextFeature, ...]:
    oracle = compiled.config.oracle
    return oracle.context if isinstance(oracle, RegressionOracleConfig) else ()


def _edges(f: ContextFeature) -> list[float]:
    assert f.low is not None and f.high is not None
    width = (f.high - f.low) / NUMERIC_BINS
    return [f.low + i * width for i in range(NUMERIC_BINS)] + [f.high]


def level_names(f: ContextFeature) -> list[str]:
    """The feature's levels in report order, ``missing`` last."""
    if f.kind == "binary":
        names = ["true", "false"]
    elif f.levels is not None:
        names = list(f.levels)
    else:
        e = _edges(f)
        names = [f"[{e[i]:g}, {e[i + 1]:g}{']' if i == NUMERIC_BINS - 1 else ')'}" for i in range(NUMERIC_BINS)]
    return [*names, MISSING]


def level_of(f: ContextFeature, value: Any) -> int:
    """The index in ``level_names(f)`` of a stored value (None: not given), read under ``f`` as a
    stored context is (a value ``f`` does not accept is missing)."""
    v = lenient([f], {f.name: value}).get(f.name)
    if v is None:
        return len(level_names(f)) - 1
    if f.kind == "binary":
        return 0 if v else 1
    if f.levels is not None:
        return f.levels.index(v)
    assert f.low is not None and f.high is not None
    return min(int((float(v) - f.low) / ((f.high - f.low) / NUMERIC_BINS)), NUMERIC_BINS - 1)


def context_report(session: Connection, experiment_id: int, compiled: CompiledVersion, k: int,
                   mean_se: MeanSe) -> list[ContextFeatureReport]:
    """The report's ``context`` section for the current version ``compiled`` over arm indices
    below ``k`` (``mean_se``: the report's mean and standard error from count, sum and sum of
    squares)."""
    features = features_of(compiled)
    if not features:
        return []
    groups = repo.context_groups(session, experiment_id, k)
    n = len(groups.contexts)
    level = np.empty((len(features), n), dtype=np.int64)
    seen: list[dict[tuple[type, Any], int]] = [{} for _ in features]
    for j, values in enumerate(_values(groups.contexts)):
        for i, f in enumerate(features):
            v = values.get(f.name)
            key = value_key(v)
            at = seen[i].get(key)
            if at is None:
                at = seen[i][key] = level_of(f, v)
            level[i, j] = at
    out = []
    for i, f in enumerate(features):
        names = level_names(f)
        sums = np.zeros((len(names), groups.totals.shape[1]))
        np.add.at(sums, level[i], groups.totals)
        out.append(ContextFeatureReport(name=f.name, kind=f.kind, levels=[
            _level(name, sums[j].reshape(k, 4), mean_se) for j, name in enumerate(names)]))
    return out


def _values(texts: list[str | None]) -> list[dict[str, Any]]:
    """The stored texts' values ({} for none), parsed in one call."""
    values = iter(parsed_all(t for t in texts if t is not None))
    return [{} if t is None else next(values) for t in texts]


def _level(name: str, per_arm: np.ndarray, mean_se: MeanSe) -> ContextLevel:
    """A level from its per-arm (decisions, rewards, sum, sum of squares) rows."""
    decisions, rewards = int(per_arm[:, 0].sum()), int(per_arm[:, 1].sum())
    mean, se = mean_se(rewards, float(per_arm[:, 2].sum()), float(per_arm[:, 3].sum()))
    return ContextLevel(
        level=name, decisions=decisions, rewards=rewards, mean_steps=mean, se=se,
        arm_shares=[float(c) / decisions if decisions else 0.0 for c in per_arm[:, 0]],
        arm_mean_steps=[mean_se(int(r), float(t), float(q))[0] for _, r, t, q in per_arm],
    )
