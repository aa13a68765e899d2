"""CPU and memory of the server, the database and the generator during a phase, from /proc."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.harness.procs import (
    ProcSample,
    StateProbe,
    event_loops,
    machine_ticks,
    process_tree,
    processes_named,
    run_queue_wait_s,
    sample_processes,
)
from sim.load.generators import Generators
from sim.load.options import LoadOptions
from sim.load.results import PhaseResult, merge

__all__ = ["PhaseRunner", "Sample", "resources", "sample"]


@dataclass(frozen=True)
class Sample:
    """One reading of the server's, the database's, this process's and the machine's CPU."""

    at: float
    server: ProcSample | None
    server_wait_s: float
    database: dict[int, float]  # CPU seconds per PostgreSQL process
    orchestrator: float  # this process's CPU seconds
    machine: tuple[float, float, float]  # busy, nice and total CPU ticks of /proc/stat


def sample(root_pid: int | None, postgres: bool) -> Sample:
    """A ``Sample`` now: the server's process tree, PostgreSQL's processes if ``postgres``."""
    pids = process_tree(root_pid) if root_pid else []
    server = sample_processes(pids) if root_pid else None
    db = {pid: sample_processes([pid]).cpu_s for pid in processes_named("postgres")} if postgres else {}
    return Sample(time.monotonic(), server, run_queue_wait_s(pids), db, time.process_time(), machine_ticks())


def server_stats(samples: list[ProcSample]) -> dict[str, Any]:
    first, last = samples[0], samples[-1]
    dt_s = max(last.at - first.at, 1e-9)
    rss = np.array([s.rss_bytes for s in samples], dtype=np.float64) / 2**20
    at = np.array([s.at for s in samples])
    slope = float(np.polyfit(at - at[0], rss, 1)[0] * 60.0) if len(samples) >= 3 else None
    return {
        "cpu_percent": round((last.cpu_s - first.cpu_s) / dt_s * 100.0, 1),  # 100 = one core
        "rss_mb_first": round(float(rss[0]), 1),
        "rss_mb_last": round(float(rss[-1]), 1),
        "rss_mb_max": round(float(rss.max()), 1),
        "rss_mb_per_min": None if slope is None else round(slope, 2),
        "processes": last.processes,
        "samples": len(samples),
    }


def resources(samples: list[Sample], res: PhaseResult) -> None:
    first, last = samples[0], samples[-1]
    span = max(last.at - first.at, 1e-9)
    if first.server is not None and last.server is not None:
        res.server = server_stats([s.server for s in samples if s.server is not None])
        # CPU time the server's event loops wanted but did not get (other processes had it).
        res.server["run_queue_wait_percent"] = round((last.server_wait_s - first.server_wait_s) / span * 100, 1)
    if last.database:  # backends that started during the phase count in full
        cpu = sum(v - first.database.get(pid, 0.0) for pid, v in last.database.items())
        res.database = {"cpu_percent": round(max(0.0, cpu) / span * 100, 1), "processes": len(last.database),
                        "note": "every process named postgres on the machine"}
    res.generator["orchestrator_cpu_percent"] = round((last.orchestrator - first.orchestrator) / span * 100, 1)
    busy, nice, total = (b - a for a, b in zip(first.machine, last.machine, strict=True))
    if total > 0:
        cpus = os.cpu_count() or 1
        res.machine = {"cpus": cpus, "busy_percent": round(busy / total * cpus * 100, 1),
                       "nice_percent": round(nice / total * cpus * 100, 1)}


class PhaseRunner:
    """Runs one phase on the generators while sampling the resources every second."""

    def __init__(self, gens: Generators, options: LoadOptions, root_pid: int | None, postgres: bool) -> None:
        self.gens, self.o, self.root_pid, self.postgres = gens, options, root_pid, postgres

    async def phase(self, name: str, rate: float, seconds: float, grace: float | None = None) -> PhaseResult:
        grace = self.o.timeout * 2 + 1 if grace is None else grace
        t0 = time.monotonic() + self.gens.start_delay()
        samples: list[Sample] = []
        stop = asyncio.Event()

        async def sampler() -> None:  # from the first intended send on, not the set-up before it
            await asyncio.sleep(max(0.0, t0 - time.monotonic()))
            samples.append(sample(self.root_pid, self.postgres))
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 1.0)
                samples.append(sample(self.root_pid, self.postgres))

        task = asyncio.create_task(sampler())
        with StateProbe(event_loops(self.root_pid), t0) as probe:
            try:
                raws = await self.gens.phase(rate, seconds, grace, t0)
            finally:
                stop.set()
                await task
        res = merge(name, rate, raws)
        resources(samples, res)
        if res.server and probe.percents():
            res.server["loop_runnable_percent"] = probe.percents()
        return res
