"""The engine on a Dask cluster against the local process pool, in the same run.

    python docs/scripts/cluster_bench.py [--runs 524288,...] [--chunk 16384] [--repeat 3] [--strategy ucb1]

Starts a Dask scheduler and ``--workers`` single-threaded workers on this machine (separate
processes: ``python -m dask scheduler`` / ``worker``), then for each run count and each repeat runs
``python -m sim bench`` once with the local pool (``--workers``) and once with ``--scheduler``,
alternately, one cell of ``--strategy`` in the stationary simulator, after one warm-up run on the
cluster (the workers' first chunks import the project; its cost is reported apart). Each is a
fresh client process, so its peak RSS is the client's own (with the local pool: the largest of
the client and its pool processes). Reports the medians of wall runs/s and of runs per CPU-second (client, pool,
scheduler and workers together: robust to a shared machine's load), their ratios, the overhead
per chunk ((cluster - pool) / chunks, wall and CPU) and the peak RSS.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil  # a dependency of distributed

ROOT = Path(__file__).resolve().parents[2]


def _bench(
    runs: int, chunk: int, strategy: str, workers: int, cluster: list[psutil.Process] | None, address: str | None,
    out: Path,
) -> tuple[float, float, float]:
    """Wall and CPU seconds of the engine for ``runs`` runs and the client's peak RSS in MB.

    CPU: the client's and its pool's (from bench's decisions per CPU-second), plus, on the
    cluster, what the scheduler and worker processes used meanwhile.
    """
    cmd = [sys.executable, "-m", "sim", "bench", "--runs", str(runs), "--chunk", str(chunk), "--repeat", "1",
           "--strategies", strategy, "--workers", str(workers), "--json", str(out)]
    if address:
        cmd += ["--scheduler", address]
    before = [_cpu([p]) for p in cluster or []]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=True)
    used = [_cpu([p]) - b for p, b in zip(cluster or [], before, strict=True)]
    cluster_cpu = sum(used)
    rate = json.loads(out.read_text())["decisions_per_s"][strategy]
    rss = re.search(r"peak RSS (\d+) MB", done.stdout)
    per_cpu = re.search(r"\(([\d.]+) M/CPU-s\)", done.stdout)
    assert rss and per_cpu, done.stdout
    if cluster:
        client = runs * 70 / (float(per_cpu.group(1)) * 1e6)
        print(f"      CPU s: client {client:.1f}, scheduler {used[0]:.1f}, workers "
              f"{', '.join(f'{u:.1f}' for u in used[1:])}", flush=True)
    return runs * 70 / rate, runs * 70 / (float(per_cpu.group(1)) * 1e6) + cluster_cpu, float(rss.group(1))


def _cpu(procs: list[psutil.Process]) -> float:
    return sum(sum(p.cpu_times()[:2]) for p in procs)


def _start_cluster(tmp: Path, workers: int) -> tuple[str, list[subprocess.Popen[bytes]]]:
    """A scheduler and ``workers`` single-threaded workers, each its own process (no nanny)."""
    addr_file = tmp / "scheduler.json"
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
                               "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(addr_file)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp)]
    while not addr_file.exists() or "address" not in addr_file.read_text():
        time.sleep(0.1)
    for _ in range(workers):
        procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", "--scheduler-file", str(addr_file),
                                       "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp))
    address = json.loads(addr_file.read_text())["address"]
    from distributed import Client

    with Client(address) as client:
        client.wait_for_workers(workers, timeout=60)
    return str(address), procs


def _report(runs: int, chunks: int, pool: list[tuple[float, float, float]],
            on: list[tuple[float, float, float]]) -> None:
    wc, cc = statistics.median(x[0] for x in on), statistics.median(x[1] for x in on)
    print(f"  {runs:,} runs, {chunks} chunks: cluster {runs / wc:,.0f} runs/s wall, {runs / cc:,.0f} runs per "
          f"CPU-second; client peak RSS {max(x[2] for x in on):.0f} MB; walls {[round(x[0], 1) for x in on]} s, "
          f"CPU {[round(x[1], 1) for x in on]} s")
    if not pool:
        return
    wp, cp = statistics.median(x[0] for x in pool), statistics.median(x[1] for x in pool)
    print(f"  {'':{len(f'{runs:,}')}}  pool: {runs / wp:,.0f} runs/s wall, {runs / cp:,.0f} runs per CPU-second; "
          f"peak RSS {max(x[2] for x in pool):.0f} MB; walls {[round(x[0], 1) for x in pool]} s, "
          f"CPU {[round(x[1], 1) for x in pool]} s")
    print(f"    cluster/pool: wall {wp / wc:.3f}, CPU {cp / cc:.3f}; overhead per chunk: wall "
          f"{(wc - wp) / chunks * 1e3:+.1f} ms, CPU {(cc - cp) / chunks * 1e3:+.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="524288", help="comma-separated run counts")
    ap.add_argument("--chunk", type=int, default=16384)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--strategy", default="ucb1")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-pool", action="store_true", help="the cluster only (for the client's peak RSS)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        address, procs = _start_cluster(tmp, a.workers)
        cluster = [psutil.Process(p.pid) for p in procs]
        try:
            print(f"{a.strategy}, stationary simulator, chunk {a.chunk:,}, {a.workers} pool processes vs "
                  f"{a.workers} single-threaded Dask workers on this machine, median of {a.repeat}")
            # The first chunks on fresh workers import the project there: measured apart, then warm.
            cold = _bench(a.chunk * a.workers, a.chunk, a.strategy, a.workers, cluster, address, tmp / "b.json")
            print(f"  cold start ({a.workers} chunks on fresh workers, imports included): wall {cold[0]:.1f} s, "
                  f"CPU {cold[1]:.1f} s", flush=True)
            c0, t0 = _cpu(cluster), time.perf_counter()
            time.sleep(10)
            print(f"  idle cluster (scheduler and workers): {(_cpu(cluster) - c0) / (time.perf_counter() - t0):.3f} "
                  f"CPU-s per wall-second", flush=True)
            for runs in (int(x) for x in a.runs.split(",")):
                pool: list[tuple[float, float, float]] = []
                on: list[tuple[float, float, float]] = []
                for _ in range(a.repeat):
                    if not a.no_pool:
                        pool.append(_bench(runs, a.chunk, a.strategy, a.workers, None, None, tmp / "b.json"))
                    on.append(_bench(runs, a.chunk, a.strategy, a.workers, cluster, address, tmp / "b.json"))
                _report(runs, -(-runs // a.chunk), pool, on)
        finally:
            for p in procs:
                p.kill()
                p.wait()


if __name__ == "__main__":
    main()
