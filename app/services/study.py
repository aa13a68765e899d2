"""The study report and the decision export of an experiment (read only).

The export is a generator of text chunks over keyset pages of the log, each page read in its own
short read transaction: memory stays constant however large the experiment, and no transaction
is held open while the client reads. Rows come in (player, day) order; a decision made, or a
reward posted, while the export runs may or may not be in it.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager

from sqlalchemy import Connection

from app.repositories import study as repo
from app.schemas.study import ArmTotal, DayReport, StudyReport, VersionReport
from app.services import experiments as experiments_service
from app.services.context_report import context_report
from app.services.experiments import VersionCache

__all__ = ["EXPORT_COLUMNS", "arm_names_by_version", "export_chunks", "report"]

EXPORT_COLUMNS = (
    "player_id", "day", "date", "arm_index", "arm_name", "probabilities", "propensity", "reason",
    "config_version", "steps", "created_at", "rewarded_at", "available_arms", "delivered", "delivered_at",
    "plan_id", "context",
)
_JSON_TEXT = ("probabilities", "available_arms", "context")  # stored JSON text, spliced into a JSON line as it is


def arm_names_by_version(session: Connection, versions: VersionCache, experiment_id: int) -> dict[int, tuple[str, ...]]:
    """Every version's arm names (404 for an unknown experiment)."""
    current = experiments_service.current_version(session, experiment_id)
    return {v: versions.get(session, experiment_id, v).arm_names for v in range(1, current + 1)}


def _arm_name(names: dict[int, tuple[str, ...]], version: int, index: int) -> str:
    arms = names.get(version, ())
    return arms[index] if index < len(arms) else f"arm {index}"


def _iso(value: object) -> str | None:
    return None if value is None else value.isoformat()  # type: ignore[attr-defined]


def _record(row: repo.ExportRow, names: dict[int, tuple[str, ...]]) -> dict[str, object]:
    return {
        "player_id": row.player_id, "day": row.day, "date": row.date.isoformat(), "arm_index": row.arm_index,
        "arm_name": _arm_name(names, row.config_version, row.arm_index), "probabilities": row.probabilities,
        "propensity": row.propensity, "reason": row.reason, "config_version": row.config_version,
        "steps": row.steps, "created_at": _iso(row.created_at), "rewarded_at": _iso(row.rewarded_at),
        "available_arms": row.available_arms, "delivered": row.delivered, "delivered_at": _iso(row.delivered_at),
        "plan_id": row.plan_id, "context": row.context,
    }


def _csv_chunk(records: list[dict[str, object]], header: bool) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    if header:
        writer.writerow(EXPORT_COLUMNS)
    writer.writerows(["" if r[c] is None else r[c] for c in EXPORT_COLUMNS] for r in records)
    return buf.getvalue()


def _jsonl_line(r: dict[str, object]) -> str:
    # probabilities, available_arms and context are stored JSON text: spliced in as they are instead of
    # parsed and re-encoded
    def value(c: str) -> str:
        v = r[c]
        if c in _JSON_TEXT:
            return v if isinstance(v, str) and v else "null"
        return json.dumps(v)

    fields = (f'"{c}":' + value(c) for c in EXPORT_COLUMNS)
    return "{" + ",".join(fields) + "}\n"


def _jsonl_chunk(records: list[dict[str, object]]) -> str:
    return "".join(_jsonl_line(r) for r in records)


def export_chunks(
    read: Callable[[], AbstractContextManager[Connection]],
    experiment_id: int,
    names: dict[int, tuple[str, ...]],
    fmt: str,
    batch: int,
) -> Iterator[str]:
    """The experiment's decisions as CSV (with a header) or JSON Lines, one page per chunk.

    ``read()`` opens a read transaction; one is opened per page.
    """
    after: tuple[int, int] | None = None
    if fmt == "csv":
        yield _csv_chunk([], header=True)
    while True:
        with read() as session:
            rows = repo.export_page(session, experiment_id, after, batch)
        if not rows:
            return
        records = [_record(r, names) for r in rows]
        yield _csv_chunk(records, header=False) if fmt == "csv" else _jsonl_chunk(records)
        if len(rows) < batch:
            return
        after = (rows[-1].internal_player, rows[-1].day)


def _mean_se(n: int, total: float, squares: float) -> tuple[float | None, float | None]:
    """Mean and its standard error sd / sqrt(n) from the count, sum and sum of squares."""
    if n == 0:
        return None, None
    mean = total / n
    if n < 2:
        return mean, None
    var = max(squares - n * mean * mean, 0.0) / (n - 1)
    return mean, math.sqrt(var / n)


def _rate(delivered: int, reports: int) -> float | None:
    """The share delivered among the decisions with a delivery report (None: none reported)."""
    return delivered / reports if reports else None


def report(session: Connection, versions: VersionCache, experiment_id: int) -> StudyReport:
    """Per version and study day, per arm and per context level (``context_report``), from SQL
    aggregates."""
    exp = experiments_service.get_experiment(session, experiment_id)
    names = arm_names_by_version(session, versions, experiment_id)
    days = repo.day_aggregates(session, experiment_id)
    counts: dict[tuple[int, int], dict[int, int]] = {}
    deliveries: dict[tuple[int, int], dict[int, tuple[int, int]]] = {}
    for c in repo.day_arm_counts(session, experiment_id):
        counts.setdefault((c.version, c.day), {})[c.arm_index] = c.decisions
        deliveries.setdefault((c.version, c.day), {})[c.arm_index] = (c.delivery_reports, c.delivered)
    arms, players = repo.arm_totals(session, experiment_id)
    by_version: dict[int, list[DayReport]] = {}
    for d in days:
        k = max(len(names.get(d.version, ())), *(i + 1 for i in counts.get((d.version, d.day), {0: 0})))
        mean, se = _mean_se(d.rewards, d.steps_sum, d.steps_sq)
        per_arm = counts.get((d.version, d.day), {})
        delivery = deliveries.get((d.version, d.day), {})
        reports, delivered = sum(r for r, _ in delivery.values()), sum(n for _, n in delivery.values())
        by_version.setdefault(d.version, []).append(DayReport(
            day=d.day, decisions=d.decisions, rewards=d.rewards, missing_share=1 - d.rewards / d.decisions,
            mean_steps=mean, se=se, arm_shares=[per_arm.get(i, 0) / d.decisions for i in range(k)],
            min_propensity=d.min_propensity, mean_propensity=d.mean_propensity,
            delivery_reports=reports, delivered=delivered, delivery_rate=_rate(delivered, reports),
            arm_delivery_rates=[_rate(delivery.get(i, (0, 0))[1], delivery.get(i, (0, 0))[0]) for i in range(k)],
        ))
    version_reports = [
        VersionReport(
            version=v, arms=list(names.get(v, ())), decisions=sum(d.decisions for d in ds),
            rewards=sum(d.rewards for d in ds), days=ds,
        )
        for v, ds in sorted(by_version.items())
    ]
    current = names.get(exp.version, ())
    totals = {a.arm_index: a for a in arms}
    arm_reports = []
    for i in range(max(len(current), *(a.arm_index + 1 for a in arms), 0)):
        a = totals.get(i, repo.ArmTotals(i, 0, 0, 0.0, 0.0))
        mean, se = _mean_se(a.rewards, a.steps_sum, a.steps_sq)
        arm_reports.append(ArmTotal(index=i, name=_arm_name(names, exp.version, i), decisions=a.decisions,
                                    rewards=a.rewards, mean_steps=mean, se=se, delivery_reports=a.delivery_reports,
                                    delivered=a.delivered, delivery_rate=_rate(a.delivered, a.delivery_reports)))
    decisions, rewards = sum(a.decisions for a in arms), sum(a.rewards for a in arms)
    return StudyReport(
        experiment_id=experiment_id, name=exp.name, current_version=exp.version, players=players,
        decisions=decisions, rewards=rewards, missing_share=1 - rewards / decisions if decisions else None,
        versions=version_reports, arms=arm_reports,
        context=context_report(session, experiment_id, versions.get(session, experiment_id, exp.version),
                               len(arm_reports), _mean_se),
    )
