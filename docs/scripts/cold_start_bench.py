"""Cold start: CPU seconds a freshly started service process has used when it first answers.

For each repeat, starts ``uvicorn app.main:app`` on a new SQLite file (the service migrates it at
start-up, as ``scripts/run.sh`` does), polls ``/readyz`` every 10 ms and, at its first 200, reads
the process's user + system CPU from ``/proc``. The same run measures two baselines the same way:
uvicorn serving the bare FastAPI app of ``sim.bench.baseline`` (polled on ``/item``), and
``python -c pass``. Also reports ``import app.main`` alone, the CPU of the module imports.

    python docs/scripts/cold_start_bench.py --repeats 7
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

from sim.harness.procs import process_tree, sample_processes
from sim.harness.server import ROOT, clean_env, free_port


def _cpu_at_first_answer(target: str, path: str, env: dict[str, str]) -> tuple[float, float]:
    port = free_port()
    cmd = [sys.executable, "-m", "uvicorn", target, "--host", "127.0.0.1", "--port", str(port),
           "--workers", "1", "--log-level", "warning", "--no-access-log"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with httpx.Client(timeout=1.0) as http:
            while True:
                if proc.poll() is not None:
                    raise RuntimeError(f"{target} exited with {proc.returncode}")
                try:
                    if http.get(f"http://127.0.0.1:{port}{path}").status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(0.01)
        wall = time.perf_counter() - t0
        cpu = sample_processes(process_tree(proc.pid)).cpu_s
        return cpu, wall
    finally:
        proc.terminate()
        proc.wait(30)


def _child_cpu(cmd: list[str], env: dict[str, str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, env=env, cwd=ROOT, check=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args()
    rows: dict[str, list[float]] = {"service": [], "service_wall": [], "baseline_app": [], "python": [],
                                    "import_app_main": []}
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            env = clean_env({"STRIDE_DATABASE_URL": f"sqlite:///{Path(tmp) / 'stride.db'}",
                             "STRIDE_ADMIN_KEY": "cold-start-bench", "STRIDE_DATA_DIR": tmp})
            cpu, wall = _cpu_at_first_answer("app.main:app", "/readyz", env)
            rows["service"].append(cpu)
            rows["service_wall"].append(wall)
        base_env = clean_env()
        rows["baseline_app"].append(_cpu_at_first_answer("sim.bench.baseline:app", "/item", base_env)[0])
        rows["python"].append(_child_cpu([sys.executable, "-c", "pass"], base_env))
        rows["import_app_main"].append(_child_cpu([sys.executable, "-c", "import app.main"], base_env))
    medians = {k: round(statistics.median(v), 3) for k, v in rows.items()}
    print(json.dumps({"repeats": args.repeats, "cpus": os.cpu_count(), "median_s": medians,
                      "runs_s": {k: [round(x, 3) for x in v] for k, v in rows.items()},
                      "service_over_baseline_app": round(medians["service"] / medians["baseline_app"], 2)},
                     indent=2))


if __name__ == "__main__":
    main()
