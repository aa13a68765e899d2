"""The engine's chunks on a Dask cluster: ``--scheduler ADDRESS`` for every command that runs the engine.

``sim.engine.run(..., scheduler=ADDRESS)`` sends each chunk - the cells, the seed and a span of run
ids - to the Dask cluster whose scheduler listens at ADDRESS and gets the chunk's block partials
back; the engine combines them exactly as it combines the local pool's, so the results are
bit-identical. At most ``IN_FLIGHT_PER_THREAD`` chunks per worker thread are in flight at once and
a chunk's partials are the only thing kept of it, so the client's memory does not grow with the
number of chunks in flight. Chunks are pure: Dask reruns those of a lost worker elsewhere.

dask is imported here only when a scheduler is given; without one nothing of it is loaded.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import importlib.metadata
import itertools
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

__all__ = ["IN_FLIGHT_PER_THREAD", "ClusterError", "add_scheduler_option", "dask_chunks"]

IN_FLIGHT_PER_THREAD = 2
# The packages whose versions decide a chunk's numbers: the workers must run the client's.
_PINNED = ("stride", "numpy", "scipy", "pydantic")


class ClusterError(RuntimeError):
    """The cluster cannot run the chunks: dask missing, the scheduler unreachable or lost, a chunk failed."""


def add_scheduler_option(parser: argparse.ArgumentParser) -> None:
    """``--scheduler ADDRESS`` (default: none, the local process pool); read it as ``args.scheduler``."""
    parser.add_argument(
        "--scheduler", metavar="ADDRESS", default=None,
        help="run the chunks on the Dask cluster whose scheduler is at ADDRESS (e.g. tcp://10.0.0.5:8786; "
             "needs the cluster extra); results are bit-identical to the local pool's. --workers is then unused")


def _versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in _PINNED}


@contextmanager
def dask_chunks(
    address: str, fn: Callable[..., Any], args: Sequence[Any], spans: Sequence[tuple[int, int]]
) -> Iterator[Iterator[tuple[int, Any]]]:
    """Yield an iterator of ``(i, fn(*args, *spans[i]))`` for every span, in completion order.

    Raises ClusterError when dask is not installed, the scheduler cannot be reached or is lost,
    the workers run other versions of the pinned packages, or a chunk fails.
    """
    try:
        from distributed import Client
    except ImportError as e:
        raise ClusterError("--scheduler needs dask.distributed: pip install -e '.[cluster]'") from e
    try:
        client = Client(address, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise ClusterError(f"cannot reach the Dask scheduler at {address}: {e}") from e
    try:
        _check_versions(client)
        yield _bounded(client, address, fn, args, spans)
    finally:
        client.close()


def _check_versions(client: Any) -> None:
    mine = _versions()
    try:
        theirs: dict[str, dict[str, str]] = client.run(_versions)
    except importlib.metadata.PackageNotFoundError as e:
        raise ClusterError(f"a worker lacks a package the chunks need ({e}): install the project there") from e
    except ModuleNotFoundError as e:
        raise ClusterError(f"a worker cannot import the simulation ({e}): install the project there") from e
    for worker, versions in theirs.items():
        if versions != mine:
            diff = ", ".join(f"{k} {versions.get(k)} (client {v})" for k, v in mine.items() if versions.get(k) != v)
            raise ClusterError(f"worker {worker} runs other versions: {diff}")


def _bounded(
    client: Any, address: str, fn: Callable[..., Any], args: Sequence[Any], spans: Sequence[tuple[int, int]]
) -> Iterator[tuple[int, Any]]:
    """Submit the spans with at most IN_FLIGHT_PER_THREAD x the cluster's threads in flight."""
    from distributed import as_completed

    token = uuid.uuid4().hex
    todo = iter(enumerate(spans))
    index: dict[str, int] = {}
    pending = as_completed(loop=client.loop)

    def refill() -> None:
        try:
            threads = sum(client.nthreads().values())
        except (OSError, TimeoutError) as e:
            raise ClusterError(f"lost the Dask scheduler at {address}; the run is abandoned ({e})") from e
        room = max(IN_FLIGHT_PER_THREAD * threads, 1) - pending.count()
        for i, span in itertools.islice(todo, max(room, 0)):
            key = f"stride-chunk-{token}-{i}"
            index[key] = i
            pending.add(client.submit(fn, *args, *span, key=key, retries=0))

    refill()
    while not pending.is_empty():
        future = next(pending)
        try:
            out = future.result()
        except Exception as e:
            # The client cancels every future when it loses the scheduler, then tries to reconnect.
            if client.status != "running" or isinstance(e, concurrent.futures.CancelledError):
                raise ClusterError(f"lost the Dask scheduler at {address}; the run is abandoned") from e
            raise ClusterError(f"chunk {index[future.key]} failed on the cluster: {e!r}") from e
        i = index.pop(future.key)
        future.release()
        refill()
        yield i, out
