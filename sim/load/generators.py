"""The generator processes (or the one in this process) and their pipe protocol."""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import os
import traceback
from dataclasses import asdict
from multiprocessing.connection import Connection as Pipe
from typing import Any

from sim.load.options import LoadOptions
from sim.load.worker import LoadWorker

__all__ = ["Generators"]


def _generator_main(pipe: Pipe, url: str, key: str, options: dict[str, Any], index: int, workers: int,
                    tag: str) -> None:
    """A generator process: runs the phases the orchestrator sends over ``pipe``."""
    options["overload"] = tuple(options["overload"])
    worker_options = LoadOptions(**options)

    async def serve() -> None:
        worker = LoadWorker(url, key, worker_options, index, workers, tag)
        loop = asyncio.get_running_loop()
        try:
            while True:
                try:
                    cmd = await loop.run_in_executor(None, pipe.recv)
                except EOFError:  # the orchestrator is gone
                    return
                if cmd[0] != "phase":
                    return
                try:
                    pipe.send(("ok", await worker.run_phase(*cmd[1:])))
                except Exception:
                    pipe.send(("error", traceback.format_exc()))
        finally:
            worker.close()

    try:
        import uvloop

        uvloop.run(serve())
    except ImportError:
        asyncio.run(serve())


class Generators:
    """The generator: in this process (``generators=0``) or in spawned processes."""

    def __init__(self, url: str, key: str, options: LoadOptions, tag: str) -> None:
        self.o = options
        self.local: LoadWorker | None = None
        self.procs: list[Any] = []
        self.pipes: list[Pipe] = []
        if options.generators == 0:
            self.local = LoadWorker(url, key, options, 0, 1, tag)
            return
        ctx = multiprocessing.get_context("spawn")
        for i in range(options.generators):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_generator_main, name=f"stride-load-{i}", daemon=True,
                               args=(child, url, key, asdict(options), i, options.generators, tag))
            proc.start()
            child.close()
            self.procs.append(proc)
            self.pipes.append(parent)

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs if p.pid is not None] if self.procs else [os.getpid()]

    def start_delay(self) -> float:
        return 0.05 if self.local is not None else 0.3  # every process starts on the same schedule

    async def phase(self, rate: float, seconds: float, grace: float, t0: float) -> list[dict[str, Any]]:
        if self.local is not None:
            return [await self.local.run_phase(rate, seconds, t0, grace)]
        for pipe in self.pipes:
            pipe.send(("phase", rate, seconds, t0, grace))
        wait = seconds + grace + 120.0
        return list(await asyncio.gather(*(_receive(p, wait) for p in self.pipes)))

    def close(self) -> None:
        if self.local is not None:
            self.local.close()
        for pipe in self.pipes:
            with contextlib.suppress(OSError):
                pipe.send(("stop",))
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)


async def _receive(pipe: Pipe, timeout: float) -> dict[str, Any]:
    """The next report of a generator process (waiting on the loop, so it can be cancelled)."""
    loop = asyncio.get_running_loop()
    ready = loop.create_future()
    loop.add_reader(pipe.fileno(), lambda: ready.done() or ready.set_result(None))
    try:
        await asyncio.wait_for(ready, timeout)
    except TimeoutError:
        raise RuntimeError(f"a generator process did not report within {timeout:.0f} s") from None
    finally:
        loop.remove_reader(pipe.fileno())
    status, payload = pipe.recv()
    if status != "ok":
        raise RuntimeError(f"a generator process failed:\n{payload}")
    return payload  # type: ignore[no-any-return]
