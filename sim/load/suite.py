"""``run_load`` against a given server, or against self-started servers per backend."""

from __future__ import annotations

import asyncio
import contextlib
import os
from pathlib import Path
from typing import Any

from sim.harness.postgres import DEFAULT_URL, temporary_database
from sim.harness.server import ServerProcess
from sim.load.options import LoadOptions, log
from sim.load.phases import run_load

__all__ = ["parse_backend", "run_load_suite"]


def parse_backend(spec: str) -> tuple[str, int]:
    name, _, workers = spec.strip().partition(":")
    if name not in ("sqlite", "postgres"):
        raise ValueError(f"unknown backend {spec!r} (sqlite[:n] or postgres[:n])")
    return name, int(workers or 1)


def run_load_suite(options: LoadOptions, backends: list[str], url: str | None = None,
                   admin_key: str | None = None,
                   postgres_url: str = DEFAULT_URL,
                   server_env: dict[str, str] | None = None) -> dict[str, Any]:
    """``run_load`` against a given server, or against self-started servers per backend."""
    runs: list[dict[str, Any]] = []
    failures: list[str] = []
    meta = {"cpus": os.cpu_count(), "note": "load generator and server share this machine's CPUs",
            "server_env": server_env or {}, "load_average_at_start": loadavg()}
    if url is not None:
        if not admin_key:
            raise ValueError("--url needs --admin-key")
        runs.append({"backend": url, **asyncio.run(run_load(url, admin_key, options))})
        return {"machine": meta, "runs": runs, "failures": failures}
    for spec in backends:
        name, workers = parse_backend(spec)
        label = f"{name}:{workers}"
        log(options, f"load: {label}")
        try:
            with contextlib.ExitStack() as stack:
                db_url = stack.enter_context(temporary_database(postgres_url, "stride_load")) if name == "postgres" else None
                server = stack.enter_context(ServerProcess(db_url, workers=workers, env=server_env))
                try:
                    out = asyncio.run(run_load(server.url, server.admin_key, options, server.root_pid,
                                               postgres=name == "postgres"))
                except Exception as exc:
                    raise RuntimeError(f"{exc}\nserver log:\n{server.log_tail(2000)}") from exc
            runs.append({"backend": label, "workers": workers, **out})
        except Exception as exc:
            failures.append(f"{label}: {type(exc).__name__}: {exc}")
            runs.append({"backend": label, "workers": workers, "error": f"{type(exc).__name__}: {exc}"})
    return {"machine": meta, "runs": runs, "failures": failures}


def loadavg() -> list[float] | None:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return None
