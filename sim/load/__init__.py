"""Open-loop load of next-arm + reward cycles: a ramp to the ceiling, a sustained phase, overload.

Cycles are sent on a schedule (cycle i at ``t0 + i / rate``), whether or not earlier ones have
been answered; a cycle is next-arm for a player and date, then the reward for that decision.
Latency is measured from the *intended* send time (so client-side queueing under overload counts,
avoiding coordinated omission).

Players (``Schedule``): a cycle takes the player that has waited longest among those with no
cycle in flight, and the player's date advances one day per visit; after 70 days a fresh player
id takes the slot, so histories stay study-sized. A player therefore never has two cycles in
flight, and its dates are sent in calendar order. (Rotating slots by cycle index would send day
d + 1 while day d is still in flight whenever latency exceeds ``players / rate``; the later date
would be decided first and the earlier one refused with 409 ``date_before_latest``, the service's
documented answer. See tests/replay/test_load_schedule.py.) A player whose cycle ended with
no answer (time-out, broken connection, cut off at the end of a phase) is retired: the server may
still act on the lost request, so a fresh id takes its slot. If every player is busy, a new slot
is added (bounded by ``max_in_flight``).

The HTTP client is ``sim.harness.http.Connection``: a minimal asyncio HTTP/1.1 keep-alive client that
costs far less CPU per request than httpx, in a pool of ``connections`` connections (one request
at a time each). The generator runs in ``generators`` spawned processes (0: in this process);
each sends its share of the same schedule (cycle i goes to process ``i % generators``, with its
own players), and this process orchestrates and samples CPU and memory from /proc every second:
the server's process tree, the generator processes, PostgreSQL's processes, and the machine.

Phases, per server:

1. ramp: rates ``start_rate * ramp_factor**i`` (up to ``max_rate``), ``step_duration`` s each;
   a step *keeps up* if it completes >= 95% of its cycles within the step plus a grace period,
   with <= 1% errors and cycle p99 below ``keep_up_p99_ms``. At the first step that does not,
   ``refine`` more steps bisect (geometrically) between the last rate that kept up and it. The
   ceiling is the completed-cycle throughput of the best step that kept up.
2. sustained: ``sustain_fraction`` x the ceiling for ``duration`` s (memory slope reported).
3. overload: one step at each multiple of the ceiling in ``overload``: how many answers are
   503/429 problem details, how fast, and how many requests time out.

Every loop is bounded (by its schedule length, a drain timeout and a cap on cycles in flight).
"""
from sim.load.options import HORIZON, START, LoadOptions
from sim.load.phases import run_load
from sim.load.results import PhaseResult
from sim.load.schedule import Schedule, Visit
from sim.load.suite import run_load_suite
from sim.load.worker import LoadWorker

__all__ = ["HORIZON", "START", "LoadOptions", "LoadWorker", "PhaseResult", "Schedule", "Visit", "run_load",
           "run_load_suite"]
