"""Virtual players replayed through the live Stride API.

- ``StrideClient``: the async HTTP client (bounded concurrency, retries, latency records);
- ``replay_cell`` / ``run_replay``: one cell / many cells of the paper, day by day on a virtual
  calendar, with the history read back and checked, and the engine comparison;
- ``Faults``: skipped days, dropped and late rewards, retried next-arm, duplicate rewards;

The server they run against is started by ``sim.harness.server``; the open-loop load generator
is ``sim.load`` (``python -m sim load``).
"""

from sim.replay.checks import core_check, summarize
from sim.replay.client import ApiError, Recorder, StrideClient, percentiles
from sim.replay.equivalence import Equivalence, compare_with_engine
from sim.replay.faults import FaultPlan, Faults
from sim.replay.run import run_replay
from sim.replay.runner import CellReplay, ReplayCheckError, experiment_body, replay_cell

__all__ = [
    "ApiError",
    "CellReplay",
    "Equivalence",
    "FaultPlan",
    "Faults",
    "Recorder",
    "ReplayCheckError",
    "StrideClient",
    "compare_with_engine",
    "core_check",
    "experiment_body",
    "percentiles",
    "replay_cell",
    "run_replay",
    "summarize",
]
