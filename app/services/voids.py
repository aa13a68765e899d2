"""Voiding a player's latest decision: the admin's way back from a decision made for a wrong date.

The rule is narrow on purpose. The log is the pure input every decision is computed from: a
decision that is not the latest has later decisions computed from it, so taking it out would make
them wrong after the fact; a decision with a reward is data (the player did that day), not a
mistake. The latest decision without a reward has influenced nothing yet: it can leave the log,
and the next next-arm decides that study day again (for the date it is asked for). It is kept in
``voided_decisions`` with who voided it, when and why; the history and summary no longer show it.
Decision randomness is a function of (seed, player, day), so with the same log and config the
day's arm comes out the same: voiding corrects a date, it does not re-draw an arm.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import Connection

from app.repositories import players as players_repo
from app.repositories import voids as repo
from app.schemas.voids import VoidedDecisionOut
from app.services import audit
from app.services import experiments as experiments_service
from app.services.audit import Actor
from app.services.errors import Conflict, NotFound
from app.services.experiments import VersionCache
from app.services.players import _out

__all__ = ["void_decision"]


def _voided_out(
    session: Connection, versions: VersionCache, experiment_id: int, player_id: str, row: repo.VoidedRow
) -> VoidedDecisionOut:
    compiled = versions.get(session, experiment_id, row.decision.config_version)
    return VoidedDecisionOut(
        decision=_out(row.decision, player_id, compiled),
        voided_at=row.voided_at,
        voided_by=row.voided_by,
        reason=row.reason,
    )


def void_decision(
    session: Connection,
    versions: VersionCache,
    experiment_id: int,
    player_id: str,
    decision_id: str,
    actor: Actor,
    reason: str | None,
    now: dt.datetime,
) -> VoidedDecisionOut:
    """Move the player's latest decision, if it has no reward, to the audit table (idempotent:
    voiding it again answers the same record), recorded in the audit log as made by ``actor``.
    NotFound / Conflict otherwise, nothing changed."""
    out, changed = _void(session, versions, experiment_id, player_id, decision_id, actor.key_id, reason, now)
    audit.record(
        session, actor, now, "decision.void", experiment_id, decision_id, changed=changed,
        player_id=player_id, reason=reason,
    )
    return out


def _void(
    session: Connection,
    versions: VersionCache,
    experiment_id: int,
    player_id: str,
    decision_id: str,
    voided_by: str,
    reason: str | None,
    now: dt.datetime,
) -> tuple[VoidedDecisionOut, bool]:
    """The void's record, and whether this call made it (False: voided already)."""
    experiments_service.require_experiment(session, experiment_id)
    player = players_repo.get_player(session, experiment_id, player_id)
    if player is None:
        raise NotFound(f"no player {player_id!r}", code="player_not_found")
    row = repo.decision(session, player.id, decision_id)
    if row is None:
        done = repo.get_voided(session, player.id, decision_id)
        if done is not None:
            return _voided_out(session, versions, experiment_id, player_id, done), False
        raise NotFound(f"player {player_id!r} has no decision {decision_id!r}", code="decision_not_found")
    if row.steps is not None:
        raise _rewarded(decision_id, row.steps)
    latest = repo.latest_day(session, player.id)
    if latest is not None and latest > row.day:
        raise _not_latest(decision_id, row.day, latest)
    # No lock on the player (a next-arm retrying under it would hold this decision's lock and wait
    # for ours: a deadlock). The delete waits for a concurrent reward of this decision or for a
    # next-arm that holds it as its previous day (players.insert_decision), on PostgreSQL; both
    # are checked afterwards. On SQLite write transactions are serialized.
    deleted = repo.delete_unrewarded(session, player.id, decision_id)
    if deleted is None:
        now_row = repo.decision(session, player.id, decision_id)
        if now_row is None:  # voided by a concurrent void (then answer its record), or erased
            done = repo.get_voided(session, player.id, decision_id)
            if done is not None:
                return _voided_out(session, versions, experiment_id, player_id, done), False
            raise NotFound(f"player {player_id!r} has no decision {decision_id!r}", code="decision_not_found")
        raise _rewarded(decision_id, now_row.steps)
    latest = repo.latest_day(session, player.id)
    if latest is not None and latest > row.day:
        raise _not_latest(decision_id, row.day, latest)  # the transaction rolls the delete back
    repo.insert_voided(session, deleted, now, voided_by, reason)
    return _voided_out(
        session, versions, experiment_id, player_id, repo.VoidedRow(deleted, now, voided_by, reason)
    ), True


def _rewarded(decision_id: str, steps: int | None) -> Conflict:
    return Conflict(
        f"decision {decision_id} has a reward (steps={steps}); a rewarded decision is data and cannot "
        "be voided (post the right steps with replace=true if the reward is wrong)",
        code="decision_rewarded",
        title="Decision has a reward",
        stored_steps=steps,
    )


def _not_latest(decision_id: str, day: int, latest: int) -> Conflict:
    return Conflict(
        f"decision {decision_id} is day {day}, and the player has decisions up to day {latest} that "
        "were computed from it; only the latest decision can be voided",
        code="decision_not_latest",
        title="Not the latest decision",
        day=day,
        latest_day=latest,
    )
