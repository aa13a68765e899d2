"""The crash replay on SQLite (SIGKILL + restart), the PostgreSQL outage replay (a private
cluster stopped in immediate mode mid-replay and started again) and the seeded determinism
replay. Run small by tests/reliability and full-size by scripts/reliability/run_full.sh; every
function returns its figures as a dict."""

from __future__ import annotations

import asyncio
import statistics
import time
from pathlib import Path
from typing import Any

import httpx

from sim.harness.api import LiveServer, create_experiment, egreedy_experiment, is_problem
from sim.harness.backends import integrity_check, postgres_backend, sqlite_backend
from sim.harness.fault_replay import Replay, ReplayStats
from sim.harness.postgres import PrivateCluster

__all__ = ["STRATEGIES", "run_pg_outage", "run_sqlite_crash", "seeded_sequences"]


def run_sqlite_crash(
    workdir: Path, *, players: int, days: int, kills: int, seed: int = 1, workers: int = 8,
    synchronous: str = "NORMAL", plan_share: float = 0.0,
) -> dict[str, Any]:
    """``plan_share`` > 0: players go offline and record plans (``Replay``), and every kill hits
    a plan request or a plan recording in flight."""
    backend = sqlite_backend(workdir, "crash.db")
    assert backend.sqlite_path is not None
    server = LiveServer(backend.url, workdir / "server.log", env={"STRIDE_SQLITE_SYNCHRONOUS": synchronous})
    server.start()
    integrity: list[str] = []
    downtimes: list[float] = []
    try:
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            _, key, _ = create_experiment(c, egreedy_experiment(f"crash-{seed}", seed=seed))
        replay = Replay(server.base_url, key, players=players, days=days, seed=seed, workers=workers,
                        plan_share=plan_share, faults_during_plans=plan_share > 0)

        async def kill_and_restart(rp: Replay, at: int) -> dict[str, Any]:
            t0 = time.perf_counter()
            server.kill9()
            result = integrity_check(backend.sqlite_path)  # type: ignore[arg-type]
            integrity.append(result)
            await asyncio.to_thread(server.start)
            downtimes.append(time.perf_counter() - t0)
            return {"at_attempt": at, "integrity": result, "downtime_s": round(downtimes[-1], 3)}

        stats = asyncio.run(replay.run(replay.random_fault_points(kills), kill_and_restart))
        counts = replay.verify()
        final_integrity = None
        server.stop()
        final_integrity = integrity_check(backend.sqlite_path)
    finally:
        server.stop()
        backend.close()
    return {
        "database": "sqlite",
        "synchronous": synchronous,
        "players": players,
        "days": days,
        "http_requests": stats.attempts,
        "http_answers": sum(stats.statuses.values()),
        "acknowledged_decisions": stats.acked_decisions,
        "acknowledged_rewards": stats.acked_rewards,
        "repeats_checked": stats.repeats_checked,
        "kills": stats.faults,
        "server_starts": server.starts,
        "transport_errors": dict(stats.transport_errors),
        "statuses": dict(sorted(stats.statuses.items())),
        "server_errors_5xx_non_503": stats.server_errors,
        "integrity_ok_after_kills": sum(r == "ok" for r in integrity),
        "integrity_results_not_ok": [r for r in integrity if r != "ok"],
        "final_integrity": final_integrity,
        "mean_restart_s": round(statistics.mean(downtimes), 3) if downtimes else None,
        "elapsed_s": round(stats.elapsed_s, 1),
        **counts,
        "violations": stats.violations[:20],
        "sequence": replay.sequence(),
        "kills_during_plan_calls": replay.faults_in_plan_calls,
    }


def run_pg_outage(
    *, players: int, days: int, outages: int = 1, outage_s: float = 3.0, seed: int = 2, workers: int = 8,
    workdir: Path,
) -> dict[str, Any]:
    """Replay against a private cluster; stop it (immediate) ``outages`` times mid-replay for
    ``outage_s`` seconds each, probing the service meanwhile; start it again; the service process
    is never restarted. Returns latency figures of the answers given during the outages."""
    cluster = PrivateCluster()
    cluster.start()
    server: LiveServer | None = None
    backend = None
    recoveries: list[float] = []
    probes: list[tuple[str, int, float, bool]] = []
    try:
        backend = postgres_backend("rel_outage", base_url=cluster.url)
        server = LiveServer(backend.url, workdir / "server-pg.log",
                            env={"STRIDE_DB_POOL_SIZE": "10", "STRIDE_DB_MAX_OVERFLOW": "5"})
        server.start()
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            _, key, _ = create_experiment(c, egreedy_experiment(f"outage-{seed}", seed=seed))
        replay = Replay(server.base_url, key, players=players, days=days, seed=seed, workers=workers,
                        timeout=10.0, give_up_s=120.0)
        base = server.base_url

        async def probe(until: float) -> None:
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as c:
                while time.monotonic() < until:
                    for path in ("/readyz", f"/players/{replay.players[0]}"):
                        t0 = time.perf_counter()
                        try:
                            r = await c.get(path, headers={"Authorization": f"Bearer {key}"})
                            probes.append((path, r.status_code, time.perf_counter() - t0, is_problem(r)))
                        except httpx.HTTPError as exc:
                            probes.append((path, -1, time.perf_counter() - t0, False))
                            replay.stats.violation(f"probe {path}: {exc!r}")
                    await asyncio.sleep(0.05)

        async def outage(rp: Replay, at: int) -> dict[str, Any]:
            await asyncio.to_thread(cluster.stop_immediate)
            rp.fault_active = True
            await probe(time.monotonic() + outage_s)
            rp.fault_active = False
            await asyncio.to_thread(cluster.start)
            t0 = time.perf_counter()
            async with httpx.AsyncClient(base_url=base, timeout=10.0) as c:
                while True:
                    r = await c.get("/readyz")
                    if r.status_code == 200:
                        break
                    if time.perf_counter() - t0 > 60:
                        raise RuntimeError("service did not recover within 60 s of the database restart")
                    await asyncio.sleep(0.05)
            recoveries.append(time.perf_counter() - t0)
            return {"at_attempt": at, "recovery_s": round(recoveries[-1], 3)}

        stats = asyncio.run(replay.run(replay.random_fault_points(outages, 0.3, 0.7), outage))
        counts = replay.verify()
    finally:
        if server is not None:
            server.stop()
        if backend is not None:
            backend.close()
        cluster.destroy()
    return _outage_figures(stats, counts, probes, recoveries, server, players=players, days=days, outage_s=outage_s)


def _outage_figures(stats: ReplayStats, counts: dict[str, Any], probes: list[tuple[str, int, float, bool]],
                    recoveries: list[float], server: LiveServer | None, *, players: int, days: int,
                    outage_s: float) -> dict[str, Any]:
    """The outage run's figures: what was answered while the database was down, and after."""
    during = stats.during_fault
    during_lat = sorted(s for _, s, _ in during) + sorted(p[2] for p in probes)
    return {
        "database": "postgres (private cluster, pg_ctl stop -m immediate)",
        "players": players,
        "days": days,
        "http_requests": stats.attempts,
        "http_answers": sum(stats.statuses.values()),
        "acknowledged_decisions": stats.acked_decisions,
        "acknowledged_rewards": stats.acked_rewards,
        "outages": stats.faults,
        "outage_s": outage_s,
        "answers_during_outage": len(during) + len(probes),
        "statuses_during_outage": _count([s for s, _, _ in during] + [p[1] for p in probes]),
        "problem_json_during_outage": sum(p for _, _, p in during) + sum(p[3] for p in probes),
        "non_503_during_outage": sum(s != 503 for s, _, _ in during)
        + sum(p[1] != 503 for p in probes if p[0] != "/healthz"),
        "outage_latency_ms_p50": _pct(during_lat, 0.5),
        "outage_latency_ms_p99": _pct(during_lat, 0.99),
        "outage_latency_ms_max": _pct(during_lat, 1.0),
        "recovery_s": [round(r, 3) for r in recoveries],
        "service_restarts": (server.starts - 1) if server else None,
        "statuses": dict(sorted(stats.statuses.items())),
        "server_errors_5xx_non_503": stats.server_errors,
        "transport_errors": dict(stats.transport_errors),
        "elapsed_s": round(stats.elapsed_s, 1),
        **counts,
        "violations": stats.violations[:20],
    }


def _count(xs: list[int]) -> dict[int, int]:
    out: dict[int, int] = {}
    for x in xs:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items()))


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(q * (len(xs) - 1) + 0.5))] * 1000, 1)


STRATEGIES: dict[str, dict[str, Any]] = {
    "egreedy": {"kind": "egreedy", "epsilon": 0.11},
    "edecr": {"kind": "edecr", "epsilon": 0.7},
    "ucb1": {"kind": "ucb1", "c": 2500},
    "ucbt": {"kind": "ucbt"},
}


def seeded_sequences(
    db_url: str, workdir: Path, *, players: int, days: int, seed: int, strategies: tuple[str, ...],
    workers: int = 4, tag: str = "",
) -> dict[str, list[tuple[str, str, int, int, float]]]:
    """Per strategy, the decision sequence of a fault-free seeded replay on a fresh database."""
    out: dict[str, list[tuple[str, str, int, int, float]]] = {}
    with LiveServer(db_url, workdir / f"server-det{tag}.log") as server:
        for name in strategies:
            with httpx.Client(base_url=server.base_url, timeout=30) as c:
                _, key, _ = create_experiment(
                    c, egreedy_experiment(f"det-{name}", seed=seed, strategy=STRATEGIES[name]))
            replay = Replay(server.base_url, key, players=players, days=days, seed=seed, workers=workers,
                            repeat_rate=0.0)
            stats = asyncio.run(replay.run())
            if stats.violations:
                raise AssertionError(stats.violations[:5])
            out[name] = replay.sequence()
    return out
