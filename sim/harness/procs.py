"""CPU, memory and scheduling of processes from /proc: what the tools report beside their load.

``process_tree`` finds a server's processes, ``sample_processes`` sums their CPU and resident
memory, ``run_queue_wait_s`` tells how long their main threads waited for a CPU, and
``StateProbe`` samples whether each event loop is runnable (a saturated loop nearly always is).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "ProcSample",
    "StateProbe",
    "event_loops",
    "machine_ticks",
    "process_tree",
    "processes_named",
    "run_queue_wait_s",
    "sample_processes",
    "status_kib",
]

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


@dataclass(frozen=True)
class ProcSample:
    """CPU seconds (user + system) and resident memory (bytes) summed over some processes."""

    at: float
    cpu_s: float
    rss_bytes: int
    processes: int


def _children(pid: int) -> list[int]:
    out: list[int] = []
    task_dir = Path(f"/proc/{pid}/task")
    try:
        for task in task_dir.iterdir():
            with contextlib.suppress(OSError):
                out += [int(c) for c in (task / "children").read_text().split()]
    except OSError:
        pass
    return out


def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (from /proc/<pid>/task/*/children)."""
    seen, todo = [], [pid]
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.append(p)
        todo += _children(p)
    return seen


def sample_processes(pids: list[int]) -> ProcSample:
    """Sum of utime + stime and of RSS over ``pids`` (processes that ended are left out)."""
    cpu = 0.0
    rss = 0
    alive = 0
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            statm = Path(f"/proc/{pid}/statm").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # the name may contain spaces
        cpu += (int(fields[11]) + int(fields[12])) / _CLK_TCK
        rss += int(statm.split()[1]) * _PAGE
        alive += 1
    return ProcSample(time.monotonic(), cpu, rss, alive)


def status_kib(pid: int, field: str = "VmRSS") -> int:
    """A KiB field of /proc/<pid>/status: resident memory (VmRSS) or its peak so far (VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/{pid}/status")


def run_queue_wait_s(pids: list[int]) -> float:
    """Seconds the main threads of ``pids`` (the event loops) spent runnable but waiting for a
    CPU (/proc/<pid>/schedstat): CPU time they wanted and the machine's other processes had."""
    total = 0
    for pid in pids:
        with contextlib.suppress(OSError, ValueError, IndexError):
            total += int(Path(f"/proc/{pid}/schedstat").read_text().split()[1])
    return total / 1e9


def machine_ticks() -> tuple[float, float, float]:
    """Busy, nice and total CPU ticks of the machine (/proc/stat)."""
    try:
        fields = [float(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return (0.0, 0.0, 0.0)
    total = sum(fields[:8])
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    return (total - idle, fields[1], total)


def processes_named(name: str) -> list[int]:
    """Every process whose command name is ``name`` (e.g. PostgreSQL's backends, ``postgres``)."""
    out = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                if Path(entry.path, "comm").read_text().strip() == name:
                    out.append(int(entry.name))
    return out


def event_loops(root_pid: int | None) -> list[int]:
    """A uvicorn server's processes that run an event loop: uvicorn itself with one worker, else
    its workers (not the supervisor, nor multiprocessing's resource tracker)."""
    if not root_pid:
        return []
    tree = process_tree(root_pid)
    if len(tree) == 1:
        return tree
    out = []
    for pid in tree[1:]:
        with contextlib.suppress(OSError):
            if b"resource_tracker" not in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.append(pid)
    return out


class StateProbe:
    """Every 10 ms, in a thread: is each process's main thread (its event loop) runnable?

    A loop that is runnable (state R: running, or waiting for a CPU) nearly all the time is
    saturated, whatever share of a CPU the machine's other processes leave it."""

    def __init__(self, pids: list[int], start: float) -> None:
        self.pids, self.start = pids, start
        self.counts = {pid: [0, 0] for pid in pids}  # pid -> [runnable samples, samples]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stride-load-probe", daemon=True)

    def _run(self) -> None:
        self._stop.wait(max(0.0, self.start - time.monotonic()))
        while not self._stop.wait(0.01):
            for pid in self.pids:
                with contextlib.suppress(OSError, ValueError):
                    stat = Path(f"/proc/{pid}/stat").read_text()
                    c = self.counts[pid]
                    c[0] += stat[stat.rindex(")") + 2] == "R"
                    c[1] += 1

    def __enter__(self) -> StateProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def percents(self) -> list[float]:
        return [round(100.0 * r / n, 1) for r, n in self.counts.values() if n]
