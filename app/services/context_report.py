"""The study report by context level (docs/context.md, "The report"): per context feature of the
experiment's current version, the decisions of each level, their mean reward and arm mix.

One SQL aggregate (``repo.context_groups``: decisions, rewards, sum and sum of squares of steps
per stored context text and arm), then one pass over its groups: each distinct text is parsed
once and read under the current features as next-arm reads a stored context (a value they do
not accept, or none, is ``missing``). Levels: binary ``true`` / ``false``; categorical its levels;
numeric ``NUMERIC_BINS`` equal bins of the declared ``[low, high]`` (the last one closed); then
``missing``. The level is the value *sent*, before a feature's ``missing`` default is applied.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Connection

from app.bandit.config import ContextFeature, RegressionOracleConfig
from app.bandit.context import lenient
from app.repositories import study as repo
from app.schemas.study import ContextFeatureReport, ContextLevel
from app.services.context import parsed
from app.services.experiments import CompiledVersion

__all__ = ["MISSING", "NUMERIC_BINS", "context_report", "level_names", "level_of"]

MISSING = "missing"
NUMERIC_BINS = 4  # quartiles of the declared range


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


def level_of(f: ContextFeature, values: dict[str, Any]) -> int:
    """The index in ``level_names(f)`` of a stored context's (already ``lenient``) value."""
    v = values.get(f.name)
    if v is None:
        return len(level_names(f)) - 1
    if f.kind == "binary":
        return 0 if v else 1
    if f.levels is not None:
        return f.levels.index(v)
    assert f.low is not None and f.high is not None
    return min(int((float(v) - f.low) / ((f.high - f.low) / NUMERIC_BINS)), NUMERIC_BINS - 1)


class _Cell:
    __slots__ = ("decisions", "rewards", "sq", "total")

    def __init__(self) -> None:
        self.decisions, self.rewards, self.total, self.sq = 0, 0, 0.0, 0.0


def context_report(session: Connection, experiment_id: int, compiled: CompiledVersion, k: int,
                   mean_se: Any) -> list[ContextFeatureReport]:
    """The report's ``context`` section for the current version ``compiled`` over ``k`` arms
    (``mean_se``: the report's mean and standard error from count, sum and sum of squares)."""
    features = features_of(compiled)
    if not features:
        return []
    groups = repo.context_groups(session, experiment_id)
    k = max(k, *(g.arm_index + 1 for g in groups), 0) if groups else k
    cells = [[[_Cell() for _ in range(k)] for _ in level_names(f)] for f in features]
    levels: dict[str | None, list[int]] = {}
    for g in groups:
        at = levels.get(g.context)
        if at is None:
            values = lenient(features, parsed(g.context) or {})
            at = levels[g.context] = [level_of(f, values) for f in features]
        for i, j in enumerate(at):
            c = cells[i][j][g.arm_index]
            c.decisions += g.decisions
            c.rewards += g.rewards
            c.total += g.steps_sum
            c.sq += g.steps_sq
    return [ContextFeatureReport(name=f.name, kind=f.kind, levels=[
        _level(name, per_arm, mean_se) for name, per_arm in zip(level_names(f), cells[i], strict=True)])
        for i, f in enumerate(features)]


def _level(name: str, per_arm: Sequence[_Cell], mean_se: Any) -> ContextLevel:
    decisions = sum(c.decisions for c in per_arm)
    mean, se = mean_se(sum(c.rewards for c in per_arm), sum(c.total for c in per_arm), sum(c.sq for c in per_arm))
    return ContextLevel(
        level=name, decisions=decisions, rewards=sum(c.rewards for c in per_arm), mean_steps=mean, se=se,
        arm_shares=[c.decisions / decisions if decisions else 0.0 for c in per_arm],
        arm_mean_steps=[mean_se(c.rewards, c.total, c.sq)[0] for c in per_arm],
    )
