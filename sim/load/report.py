"""The summary of a load run: the ceiling, the sustained phase, the overload answers, the targets."""

from __future__ import annotations

from typing import Any

from sim.load.options import LoadOptions
from sim.load.results import PhaseResult

__all__ = ["keeps_up", "overload_view", "step_view", "summarize"]


def keeps_up(p: PhaseResult, o: LoadOptions) -> bool:
    p99 = p.latency_ms["cycle"].get("p99")
    return (
        p.completed >= 0.95 * p.scheduled
        and p.errors <= 0.01 * max(p.scheduled, 1)
        and p99 is not None and p99 <= o.keep_up_p99_ms
    )


def step_view(p: PhaseResult) -> dict[str, Any]:
    lag_p99 = p.send_lag_ms.get("p99")
    per_proc = p.generator.get("cpu_percent_per_process") or [0.0]
    return {
        "offered_cycles_per_s": p.offered_rate,
        "achieved_cycles_per_s": p.achieved_cycles_per_s,
        "cycle_p99_ms": p.latency_ms["cycle"].get("p99"),
        "errors": p.errors,
        "server_cpu_percent": p.server.get("cpu_percent"),
        "server_run_queue_wait_percent": p.server.get("run_queue_wait_percent"),
        "server_loop_runnable_percent": p.server.get("loop_runnable_percent"),
        "generator_cpu_percent": p.generator.get("cpu_percent"),
        "database_cpu_percent": p.database.get("cpu_percent"),
        "machine_busy_percent": p.machine.get("busy_percent"),
        "generator_send_lag_p99_ms": lag_p99,
        # The generator cannot be what limits the step if it starts its cycles on time and has
        # CPU to spare.
        "generator_limited": bool((lag_p99 is not None and lag_p99 > 50.0) or max(per_proc) > 90.0),
    }


def overload_view(p: PhaseResult, multiple: float) -> dict[str, Any]:
    st = p.statuses
    shed = st.get("503", 0) + st.get("429", 0)
    timeouts, queued = st.get("timeout", 0), st.get("client_queue_timeout", 0)
    answered_2xx = sum(v for k, v in st.items() if k.startswith("2"))
    return {
        "multiple": multiple,
        "offered_cycles_per_s": p.offered_rate,
        "scheduled_cycles": p.scheduled,
        "completed_cycles": p.completed,
        "answers": p.requests,
        "answered_2xx": answered_2xx,
        "shed_503": st.get("503", 0),
        "shed_429": st.get("429", 0),
        "shed_problem_json": p.shed_problem_json,
        "shed_latency_ms": p.shed_latency_ms,
        "shed_latency_from_intended_ms": p.shed_latency_from_intended_ms,
        "latency_2xx_ms": {k: p.latency_ms[k] for k in ("next_arm", "reward")},
        "timeouts": timeouts,
        "client_queue_timeouts": queued,
        "unfinished": st.get("unfinished", 0),
        "other_errors": p.errors - shed - timeouts - queued - st.get("unfinished", 0),
        "statuses": dict(sorted(st.items())),
        "problems": dict(sorted(p.problems.items())),
        "server_cpu_percent": p.server.get("cpu_percent"),
        "generator_cpu_percent": p.generator.get("cpu_percent"),
    }


def summarize(o: LoadOptions, ceiling: float, best: PhaseResult | None, saturated: PhaseResult | None,
              s: PhaseResult, overload: list[PhaseResult]) -> dict[str, Any]:
    """The run's summary: the ceiling and its step, the sustained phase, the overload steps, and
    which targets were met."""
    req_p99 = [s.latency_ms[k].get("p99") for k in ("next_arm", "reward")]
    summary: dict[str, Any] = {
        "ceiling_cycles_per_s": round(ceiling, 1),
        "ceiling_requests_per_s": round(2 * ceiling, 1),
        "ceiling_step": step_view(best) if best is not None else None,
        "first_saturated_step": step_view(saturated) if saturated is not None else None,
        "sustained_cycles_per_s": s.achieved_cycles_per_s,
        "sustained_requests_per_s": s.achieved_requests_per_s,
        "sustained_latency_ms": {k: s.latency_ms[k] for k in ("next_arm", "reward", "cycle")},
        "sustained_errors": s.errors,
        "sustained_problems": dict(s.problems),
        "server": s.server,
        "generator": s.generator,
        "database": s.database,
        "machine": s.machine,
        "targets": {
            "zero_errors_at_sustained": s.errors == 0,
            "p99_le_25ms_at_sustained": all(p is not None and p <= 25.0 for p in req_p99),
            "memory_flat": (s.server.get("rss_mb_per_min") is not None and abs(s.server["rss_mb_per_min"]) < 1.0)
            if s.server else None,
        },
        "overload": [overload_view(p, m) for p, m in zip(overload, o.overload, strict=False)],
    }
    if overload:
        views = summary["overload"]
        summary["targets"]["overload_no_timeouts"] = all(v["timeouts"] + v["client_queue_timeouts"] == 0
                                                         for v in views)
        summary["targets"]["overload_sheds_fast"] = all(
            v["shed_503"] + v["shed_429"] > 0 and (v["shed_latency_ms"]["p99"] or 0.0) <= 100.0 for v in views)
    return summary
