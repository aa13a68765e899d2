"""Population priors: computing, storing and serving the experiment's prior snapshots.

A snapshot is the core's ``fit_prior`` over every player's state, each state being the core's
``Policy.fold`` of the player's decisions made up to the cut-off with the rewards logged up to it
(``rewarded_at <= cutoff``), under the experiment's config version (its oracle and pooling
parameters): the state next-arm would fold for the player at the cut-off. Only the rewarded
decisions are read (an unobserved day leaves the fold's state as it is), as four
comma-separated lists per chunk that numpy parses. Players are folded in ascending id order, a chunk of players at a time (the
memory held is one chunk's rows, not the experiment's); ``fit_prior`` is deterministic whatever
the order of the players' rows, so the same rows give the same bits on any database.

Snapshots are immutable and there is one per (experiment, config version, period): the period
is the schedule's (``daily:YYYY-MM-DD`` for ``{"daily_at_utc_hour": H}``, cut-off at that day's
H:00 UTC) or a manual refresh's (``manual:<cut-off, ISO 8601 UTC, microseconds>``). The insert is
``ON CONFLICT DO NOTHING`` on the UNIQUE constraint, so with several processes computing the
same period exactly one row is written and the others answer it; the computation itself is done
once, under the database's process lock of the period (``Database.process_lock``): the processes
that waited for it find the snapshot made. The service computes in its worker process
(``app.services.workers``), so the folding does not hold the GIL of the process serving decisions.

Next-arm decides with the latest snapshot (highest id) of the experiment's current version:
one indexed lookup of its id per decision, the parsed prior cached per (experiment, version)
and replaced when the id changes. A snapshot whose params are NULL (too few data when it was
computed) means unpooled decisions; so does no snapshot at all.

The modules: ``periods`` (the period keys and cut-offs), ``compute`` (folding the histories and
fitting the prior), ``snapshots`` (refreshing, listing and caching the snapshots), ``schedule``
(the background task of scheduled refreshes).
"""

from app.services.priors.compute import PLAYERS_PER_CHUNK, ComputedPrior, PriorComputer, compute_prior
from app.services.priors.periods import manual_period, scheduled_period
from app.services.priors.schedule import PriorScheduler
from app.services.priors.snapshots import PriorCache, Refreshed, list_snapshots, refresh

__all__ = [
    "PLAYERS_PER_CHUNK",
    "ComputedPrior",
    "PriorCache",
    "PriorComputer",
    "PriorScheduler",
    "Refreshed",
    "compute_prior",
    "list_snapshots",
    "manual_period",
    "refresh",
    "scheduled_period",
]
