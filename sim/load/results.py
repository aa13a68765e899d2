"""A phase's figures, merged from every generator's raw records."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sim.replay.client import percentiles

__all__ = ["PhaseResult", "merge", "pcts"]


def pcts(values: Iterable[float], qs: Iterable[float] = (50, 95, 99)) -> dict[str, float | int | None]:
    """n, pXX and max in milliseconds of values in seconds."""
    arr = np.asarray(list(values), dtype=np.float64)
    out: dict[str, float | int | None] = {"n": int(arr.size)}
    out.update(percentiles(arr, qs))
    out["max"] = None if arr.size == 0 else round(float(arr.max()) * 1000.0, 3)
    return out


@dataclass
class PhaseResult:
    name: str
    offered_rate: float
    seconds: float
    scheduled: int = 0
    completed: int = 0
    requests: int = 0
    statuses: Counter[str] = field(default_factory=Counter)
    problems: Counter[str] = field(default_factory=Counter)  # "503 overloaded": count
    problem_examples: dict[str, list[Any]] = field(default_factory=dict)
    latency_ms: dict[str, dict[str, float | int | None]] = field(default_factory=dict)
    shed_latency_ms: dict[str, float | int | None] = field(default_factory=dict)  # from the send
    shed_latency_from_intended_ms: dict[str, float | int | None] = field(default_factory=dict)
    shed_problem_json: int = 0
    send_lag_ms: dict[str, float | int | None] = field(default_factory=dict)
    achieved_cycles_per_s: float = 0.0
    achieved_requests_per_s: float = 0.0
    errors: int = 0
    server: dict[str, Any] = field(default_factory=dict)
    generator: dict[str, Any] = field(default_factory=dict)
    database: dict[str, Any] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["statuses"] = dict(sorted(self.statuses.items()))
        d["problems"] = dict(sorted(self.problems.items()))
        return d


def merge(name: str, rate: float, raws: list[dict[str, Any]]) -> PhaseResult:
    t0 = min(r["t0"] for r in raws)
    send_end = max(r["send_end"] for r in raws)
    end = max(r["end"] for r in raws)
    res = PhaseResult(name, rate, round(end - t0, 3))
    lat: dict[str, list[float]] = {"next_arm": [], "reward": [], "cycle": []}
    shed_send: list[float] = []
    shed_intended: list[float] = []
    lag: list[float] = []
    for r in raws:
        res.scheduled += r["scheduled"]
        res.completed += r["completed"]
        res.statuses.update(r["statuses"])
        res.problems.update(r["problems"])
        res.shed_problem_json += r["shed_problem_json"]
        for k, v in r["examples"].items():
            res.problem_examples.setdefault(k, []).extend(v[: max(0, 3 - len(res.problem_examples.get(k, [])))])
        for k in lat:
            lat[k] += r["lat"][k]
        shed_send += r["shed_send"]
        shed_intended += r["shed_intended"]
        lag += r["send_lag"]
    res.requests = sum(v for k, v in res.statuses.items() if k.isdigit())
    res.errors = sum(v for k, v in res.statuses.items() if not k.startswith("2"))
    res.latency_ms = {k: pcts(v) for k, v in lat.items()}
    res.shed_latency_ms = pcts(shed_send)
    res.shed_latency_from_intended_ms = pcts(shed_intended)
    res.send_lag_ms = pcts(lag)
    span = max(end - t0, send_end - t0, 1e-9)  # completions that straggle past the window count too
    res.achieved_cycles_per_s = round(res.completed / span, 1)
    res.achieved_requests_per_s = round(res.requests / span, 1)
    res.generator = {
        "processes": len(raws),
        "cpu_percent": round(sum(r["cpu_s"] for r in raws) / span * 100.0, 1),  # 100 = one core
        "cpu_percent_per_process": [round(r["cpu_s"] / span * 100.0, 1) for r in raws],
        "players": sum(r["players"] for r in raws),
        "retired_players": sum(r["retired_players"] for r in raws),
        "connections_opened": sum(r["connections_opened"] for r in raws),
    }
    return res
