"""API keys: generated once, stored as prefix + SHA-256, compared in constant time, revocable."""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from sqlalchemy import Connection

from app.repositories import experiments as repo
from app.schemas.experiments import ApiKeyCreated, ApiKeyOut
from app.services import audit
from app.services.audit import ENV_ADMIN, Actor
from app.services.dates import DateRule
from app.services.errors import Forbidden, Invalid, NotFound, Unauthorized

__all__ = [
    "ROLES",
    "Principal",
    "PrincipalCache",
    "Role",
    "authenticate",
    "check_expiry",
    "create_key",
    "hash_key",
    "list_keys",
    "own_key",
    "register_admin_key",
    "revoke_key",
]

Role = Literal["admin", "manager", "analyst", "client"]
ROLES: tuple[Role, ...] = ("admin", "manager", "analyst", "client")
_ROLE_TAG = {"admin": "sta", "manager": "stm", "analyst": "stn", "client": "stc"}
# The roles a manager key may issue and revoke (on its own experiment).
MANAGED_ROLES = frozenset({"client", "analyst"})


@dataclass(frozen=True)
class Principal:
    role: Role
    key_id: str | None  # None for the admin key from the environment
    experiment_id: int | None  # None: every experiment (admin; an analyst key of all experiments)
    current_version: int | None = None  # of the key's experiment, read with the key
    dates: DateRule | None = None  # the key's experiment's date rule, read with the key
    expires_at: dt.datetime | None = None

    @property
    def actor(self) -> Actor:
        """Who this key is in the audit log."""
        return Actor(self.key_id or ENV_ADMIN, self.role)


class PrincipalCache:
    """Authenticated principals by key digest, for ``ttl_s`` seconds (0 turns it off).

    Per process. Any admin write in this process clears it, so a revoked key, a new experiment
    version or a changed date rule takes effect here at once; in other processes within ``ttl_s``.
    Only successful authentications are cached, keyed by the SHA-256 of the key, never the key.
    """

    def __init__(self, ttl_s: float, max_entries: int = 10_000, clock: Callable[[], float] = time.monotonic) -> None:
        self.ttl_s, self.max_entries, self.clock = ttl_s, max_entries, clock
        self._entries: OrderedDict[str, tuple[float, Principal]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, token: str) -> Principal | None:
        if self.ttl_s <= 0:
            return None
        digest = hash_key(token)
        with self._lock:
            entry = self._entries.get(digest)
            if entry is None:
                return None
            if entry[0] <= self.clock():
                del self._entries[digest]
                return None
            return entry[1]

    def put(self, token: str, principal: Principal) -> None:
        if self.ttl_s <= 0:
            return
        with self._lock:
            self._entries[hash_key(token)] = (self.clock() + self.ttl_s, principal)
            if len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _key_out(row: repo.KeyRow) -> ApiKeyOut:
    return ApiKeyOut(
        id=row.id,
        prefix=row.prefix,
        role=row.role,  # type: ignore[arg-type]
        experiment_id=row.experiment_id,
        label=row.label,
        created_at=row.created_at,
        revoked_at=row.revoked_at,
        revoked=row.revoked_at is not None,
        expires_at=row.expires_at,
    )


def _prefix(key: str) -> str | None:
    # <tag>_<12 hex id>_<secret>
    parts = key.split("_", 2)
    if len(parts) != 3 or parts[0] not in _ROLE_TAG.values() or len(parts[1]) != 12:
        return None
    return f"{parts[0]}_{parts[1]}"


def _scope_rule(role: Role, experiment_id: int | None) -> None:
    if role == "admin" and experiment_id is not None:
        raise ValueError("an admin key belongs to no experiment")
    if role in ("manager", "client") and experiment_id is None:
        raise ValueError(f"a {role} key belongs to one experiment")


def create_key(
    session: Connection,
    role: Role,
    experiment_id: int | None,
    label: str | None,
    now: dt.datetime,
    *,
    expires_at: dt.datetime | None = None,
    actor: Actor | None = None,
) -> ApiKeyCreated:
    """A new key of ``role`` (scoped to ``experiment_id``; None: global), recorded in the audit
    log as made by ``actor`` (None: not recorded, e.g. the demo's keys)."""
    _scope_rule(role, experiment_id)
    if expires_at is not None and expires_at <= now:
        raise Invalid(
            f"expires_at {expires_at.isoformat()} is not after now ({now.isoformat()})", code="expires_in_past"
        )
    if actor is not None and actor.role == "manager" and role not in MANAGED_ROLES:
        raise _manager_refused(role)
    ident = secrets.token_hex(6)
    prefix = f"{_ROLE_TAG[role]}_{ident}"
    key = f"{prefix}_{secrets.token_urlsafe(32)}"
    row = repo.insert_key(
        session,
        key_id=f"key_{ident}",
        prefix=prefix,
        key_hash=hash_key(key),
        role=role,
        experiment_id=experiment_id,
        label=label,
        now=now,
        expires_at=expires_at,
    )
    if actor is not None:
        audit.record(
            session, actor, now, "key.create", experiment_id, row.id, role=role, label=label,
            expires_at=None if expires_at is None else expires_at.isoformat(),
        )
    return ApiKeyCreated(**_key_out(row).model_dump(), key=key)


def _manager_refused(role: str) -> Forbidden:
    return Forbidden(
        f"a manager key issues and revokes client and analyst keys only, not {role} keys", code="role_forbidden"
    )


def register_admin_key(session: Connection, key: str, label: str | None, now: dt.datetime) -> bool:
    """Store a given admin key (hashed) unless it is stored already; True if it was added."""
    if _prefix(key) is None or not key.startswith(_ROLE_TAG["admin"] + "_"):
        raise ValueError("not an admin key of this service (sta_<12 hex>_<secret>)")
    if repo.find_key_by_hash(session, hash_key(key)) is not None:
        return False
    prefix = _prefix(key)
    assert prefix is not None
    repo.insert_key(
        session,
        key_id="key_" + prefix.split("_")[1],
        prefix=prefix,
        key_hash=hash_key(key),
        role="admin",
        experiment_id=None,
        label=label,
        now=now,
    )
    return True


def authenticate(session: Connection, token: str, env_admin_key: str | None, now: dt.datetime) -> Principal:
    """The principal a bearer token stands for; Unauthorized for a missing, unknown, revoked or
    expired key."""
    digest = hash_key(token)
    if env_admin_key and hmac.compare_digest(digest, hash_key(env_admin_key)):
        return Principal("admin", None, None)
    prefix = _prefix(token)
    row = repo.find_key(session, prefix) if prefix else None
    if row is None or not hmac.compare_digest(digest, row.key_hash):
        raise Unauthorized("unknown API key", code="invalid_key")
    if row.revoked:
        raise Unauthorized("this API key was revoked", code="revoked_key")
    check_expiry(row.expires_at, now)
    dates = None
    if row.experiment_created_at is not None and row.calendar is not None:
        dates = DateRule.of(row.calendar, row.experiment_created_at, row.max_days_ahead, row.max_days_behind)
    return Principal(
        row.role, row.id, row.experiment_id, row.current_version, dates, row.expires_at  # type: ignore[arg-type]
    )


def check_expiry(expires_at: dt.datetime | None, now: dt.datetime) -> None:
    if expires_at is not None and expires_at <= now:
        raise Unauthorized("this API key expired", code="expired_key")


def own_key(session: Connection, principal: Principal) -> ApiKeyOut:
    """The stored key a principal stands for (the environment's admin key: a record of it)."""
    row = repo.get_key(session, principal.key_id) if principal.key_id is not None else None
    if row is None:
        return ApiKeyOut(
            id=ENV_ADMIN, prefix="", role="admin", experiment_id=None, label="STRIDE_ADMIN_KEY",
            created_at=dt.datetime(1970, 1, 1, tzinfo=dt.UTC), revoked_at=None, revoked=False, expires_at=None,
        )
    return _key_out(row)


def list_keys(session: Connection, experiment_id: int) -> list[ApiKeyOut]:
    """Every key of the experiment, of every role (never the keys themselves)."""
    return [_key_out(r) for r in repo.list_keys(session, experiment_id)]


def revoke_key(session: Connection, experiment_id: int, key_id: str, now: dt.datetime, actor: Actor) -> None:
    """Revoke (idempotently) a key of this experiment, recorded in the audit log; NotFound for
    any other id. A manager revokes client and analyst keys only."""
    row = repo.get_key(session, key_id)
    if row is None or row.experiment_id != experiment_id:
        raise NotFound(f"experiment {experiment_id} has no key {key_id!r}", code="key_not_found")
    if actor.role == "manager" and row.role not in MANAGED_ROLES:
        raise _manager_refused(row.role)
    changed = repo.revoke_key(session, key_id, now)
    audit.record(session, actor, now, "key.revoke", experiment_id, key_id, changed=changed, role=row.role)
