"""The engine's chunks on a Dask cluster: the same bytes as the local pool, faults, clear errors."""

import importlib.metadata
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import dask
import pytest
from distributed import Client, LocalCluster

from sim.__main__ import main

ROOT = Path(__file__).resolve().parents[2]
# Three chunks, the last one a partial block: 2 x 4096 + 500 runs.
REPRODUCE = ["reproduce", "--runs", "8692", "--chunk", "4096", "--seed", "5", "--no-figures", "--no-progress"]
TUNE = ["tune", "--runs", "8692", "--chunk", "4096", "--seed", "5", "--no-progress",
        "--grid-c", "1600,2500", "--grid-egreedy", "0.03,0.11", "--grid-edecr", "0.7"]


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      scheduler_port=0, dashboard_address="127.0.0.1:0") as lc:
        yield lc


@pytest.fixture(scope="module")
def local_reproduce(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("local")
    assert main([*REPRODUCE, "--workers", "2", "--out", str(out)]) == 0
    return out


def _same_files(a: Path, b: Path) -> None:
    for name in ("results.json", "daily.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


@pytest.mark.slow
def test_reproduce_on_a_cluster_writes_the_local_pool_bytes(
    cluster: LocalCluster, local_reproduce: Path, tmp_path: Path
) -> None:
    assert main([*REPRODUCE, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path)]) == 0
    _same_files(local_reproduce, tmp_path)


@pytest.mark.slow
def test_tune_on_a_cluster_writes_the_local_pool_bytes(cluster: LocalCluster, tmp_path: Path) -> None:
    local, remote = tmp_path / "local.json", tmp_path / "cluster.json"
    assert main([*TUNE, "--workers", "2", "--json", str(local)]) == 0
    assert main([*TUNE, "--scheduler", cluster.scheduler_address, "--json", str(remote)]) == 0
    assert local.read_bytes() == remote.read_bytes()


@pytest.mark.slow
def test_a_killed_worker_does_not_change_the_result(
    cluster: LocalCluster, local_reproduce: Path, tmp_path: Path
) -> None:
    rc: list[int] = []
    command = threading.Thread(target=lambda: rc.append(
        main([*REPRODUCE, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path)])))
    with Client(cluster, set_as_default=False) as client:
        command.start()
        victim, key = _first_busy_worker(client)
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        command.join(timeout=120)
        assert not command.is_alive() and rc == [0]
        # The chunk the killed worker held was put back and computed again.
        scheduler = cluster.scheduler
        assert scheduler is not None
        assert sum(t[2] == "processing" for t in scheduler.story(key)) >= 2
        client.wait_for_workers(2, timeout=60)
    _same_files(local_reproduce, tmp_path)


def _first_busy_worker(client: Client) -> tuple[str, str]:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        for worker, keys in client.processing().items():
            chunks = [k for k in keys if str(k).startswith("stride-chunk-")]
            if chunks:
                return worker, chunks[0]
        time.sleep(0.05)
    raise AssertionError("no chunk reached a worker")


def test_workers_with_other_versions_are_refused(
    cluster: LocalCluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    real = importlib.metadata.version
    # Only this process (the client) sees another numpy; the workers report their real one.
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.0" if name == "numpy" else real(name))
    assert main([*REPRODUCE, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "runs other versions: numpy" in err and "(client 0.0)" in err
    assert not (tmp_path / "results.json").exists()


@pytest.mark.parametrize("command", ["reproduce", "tune", "bench"])
def test_an_unreachable_scheduler_is_a_clear_error(
    command: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    args = {"reproduce": [*REPRODUCE, "--out", str(tmp_path)], "tune": TUNE,
            "bench": ["bench", "--runs", "8192", "--repeat", "1", "--strategies", "ucb1"]}[command]
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        assert main([*args, "--scheduler", "tcp://127.0.0.1:9"]) == 1
    assert capsys.readouterr().err.startswith(
        f"python -m sim {command}: cannot reach the Dask scheduler at tcp://127.0.0.1:9")


@pytest.mark.slow
def test_a_lost_scheduler_ends_the_command_with_an_error(tmp_path: Path) -> None:
    log = tmp_path / "scheduler.log"
    addr_file = tmp_path / "scheduler.json"
    with log.open("w") as log_out:
        scheduler = subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(addr_file)], stdout=log_out, stderr=subprocess.STDOUT, cwd=tmp_path)
    worker = None
    try:
        _wait_for(addr_file.exists)
        worker = subprocess.Popen(
            [sys.executable, "-m", "dask", "worker", "--scheduler-file", str(addr_file), "--nthreads", "1",
             "--no-nanny", "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
        address = _scheduler_address(addr_file)
        command = subprocess.Popen(
            [sys.executable, "-m", "sim", *REPRODUCE, "--runs", "200000", "--scheduler", address,
             "--out", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        _wait_for(lambda: "Receive client connection" in log.read_text())
        time.sleep(1.0)
        scheduler.kill()
        _, err = command.communicate(timeout=90)  # a hang fails here
        assert command.returncode == 1
        assert f"lost the Dask scheduler at {address}" in err
        assert not (tmp_path / "out" / "results.json").exists()
    finally:
        for p in (scheduler, worker):
            if p is not None:
                p.kill()
                p.wait()


def _scheduler_address(path: Path) -> str:
    _wait_for(lambda: "address" in path.read_text())
    return str(json.loads(path.read_text())["address"])


def _wait_for(ready: Callable[[], bool], timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline:
            raise AssertionError("timed out waiting")
        time.sleep(0.05)


@pytest.mark.slow
def test_the_local_pool_imports_no_dask(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from sim.__main__ import main\n"
        f"assert main({[*TUNE, '--simulator', 'stationary', '--workers', '2']!r}) == 0\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed'))\n"
        "assert 'sim.engine' in sys.modules and not loaded, loaded\n"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
