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
from app.services.dates import DateRule
from app.services.errors import NotFound, Unauthorized

__all__ = [
    "Principal",
    "PrincipalCache",
    "authenticate",
    "create_key",
    "hash_key",
    "list_client_keys",
    "register_admin_key",
    "revoke_client_key",
]

Role = Literal["admin", "client"]
_ROLE_TAG = {"admin": "sta", "client": "stc"}


@dataclass(frozen=True)
class Principal:
    role: Role
    key_id: str | None  # None for the admin key from the environment
    experiment_id: int | None
    current_version: int | None = None  # of the client key's experiment, read with the key
    dates: DateRule | None = None  # the client key's experiment's date rule, read with the key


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
    )


def _prefix(key: str) -> str | None:
    # <tag>_<12 hex id>_<secret>
    parts = key.split("_", 2)
    if len(parts) != 3 or parts[0] not in _ROLE_TAG.values() or len(parts[1]) != 12:
        return None
    return f"{parts[0]}_{parts[1]}"


def create_key(
    session: Connection, role: Role, experiment_id: int | None, label: str | None, now: dt.datetime
) -> ApiKeyCreated:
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
    )
    return ApiKeyCreated(**_key_out(row).model_dump(), key=key)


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


def authenticate(session: Connection, token: str, env_admin_key: str | None) -> Principal:
    """The principal a bearer token stands for; Unauthorized for a missing, unknown or revoked key."""
    digest = hash_key(token)
    if env_admin_key and hmac.compare_digest(digest, hash_key(env_admin_key)):
        return Principal("admin", None, None)
    prefix = _prefix(token)
    row = repo.find_key(session, prefix) if prefix else None
    if row is None or not hmac.compare_digest(digest, row.key_hash):
        raise Unauthorized("unknown API key", code="invalid_key")
    if row.revoked:
        raise Unauthorized("this API key was revoked", code="revoked_key")
    dates = None
    if row.experiment_created_at is not None and row.calendar is not None:
        dates = DateRule.of(row.calendar, row.experiment_created_at, row.max_days_ahead, row.max_days_behind)
    return Principal(row.role, row.id, row.experiment_id, row.current_version, dates)  # type: ignore[arg-type]


def list_client_keys(session: Connection, experiment_id: int) -> list[ApiKeyOut]:
    return [_key_out(r) for r in repo.list_keys(session, experiment_id)]


def revoke_client_key(session: Connection, experiment_id: int, key_id: str, now: dt.datetime) -> None:
    """Revoke (idempotently) a client key of this experiment; NotFound for any other id."""
    row = repo.get_key(session, key_id)
    if row is None or row.experiment_id != experiment_id:
        raise NotFound(f"experiment {experiment_id} has no key {key_id!r}", code="key_not_found")
    repo.revoke_key(session, key_id, now)
