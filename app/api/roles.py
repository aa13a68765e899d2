"""Which key roles each endpoint accepts: the one table the key checks (``app.api.deps``), the
OpenAPI document (``x-roles`` and a line of each operation's description) and the role table
of docs/service.md (``roles_markdown``, checked by a test) are all made from.

Roles (``app.services.keys.ROLES``):

- ``admin``: everything, on every experiment (global).
- ``manager``: one experiment: read it, change its config, issue and revoke its client and
  analyst keys, void decisions, refresh priors, read its audit log and study.
- ``analyst``: read only, one experiment or all: experiment and version reads, report, export,
  evaluate, prior snapshots, audit log, dashboard.
- ``client``: the ``/players/...`` calls of its experiment.

A key whose role an endpoint does not accept gets 403 ``role_forbidden`` (whatever the path
names); a manager or analyst key of one experiment asking about another gets 404
``experiment_not_found``, as for an experiment that does not exist.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from app.services.keys import ROLES, Role

__all__ = ["ENDPOINT_ROLES", "ROLES", "WRITES", "roles_line", "roles_markdown"]

_ALL: tuple[Role, ...] = ("admin", "manager", "analyst")
_MANAGE: tuple[Role, ...] = ("admin", "manager")
_CLIENT: tuple[Role, ...] = ("client",)

# operationId (the route function's name) -> the roles it accepts, in ROLES order. An endpoint
# missing here accepts no key at all (app.api.deps refuses it: a new route must be added).
ENDPOINT_ROLES: Mapping[str, tuple[Role, ...]] = MappingProxyType({
    # experiments and their versions
    "create_experiment": ("admin",),
    "list_experiments": _ALL,  # a key of one experiment lists only that one
    "get_experiment": _ALL,
    "update_experiment": _MANAGE,
    "get_version": _ALL,
    # keys
    "get_own_key": ("admin", "manager", "analyst", "client"),
    "create_key": _MANAGE,  # a manager issues client and analyst keys only
    "list_keys": _MANAGE,
    "revoke_key": _MANAGE,  # a manager revokes client and analyst keys only
    # audit, voids, priors, the study
    "list_audit": _ALL,
    "void_decision": _MANAGE,
    "refresh_prior": _MANAGE,
    "list_priors": _ALL,
    "evaluate": _ALL,
    "export": _ALL,
    "report": _ALL,
    # the players' own calls
    "next_arm": _CLIENT,
    "create_plan": _CLIENT,
    "post_reward": _CLIENT,
    "post_delivery": _CLIENT,
    "get_player": _CLIENT,
    "get_history": _CLIENT,
    "delete_player": _CLIENT,
})

# The operations that write (an analyst key never gets a 2xx from one of them).
WRITES = frozenset({
    "create_experiment", "update_experiment", "create_key", "revoke_key", "void_decision",
    "refresh_prior", "next_arm", "create_plan", "post_reward", "post_delivery", "delete_player",
})


def roles_line(operation: str) -> str:
    """The sentence each operation's OpenAPI description ends with."""
    roles = ENDPOINT_ROLES[operation]
    return "Key roles: " + ", ".join(roles) + "."


def roles_markdown(paths: Mapping[str, Mapping[str, str]]) -> str:
    """The endpoint x role table of docs/service.md; ``paths``: operationId -> {"method", "path"}."""
    head = "| endpoint | " + " | ".join(ROLES) + " |"
    lines = [head, "| --- |" + " :---: |" * len(ROLES)]
    for operation, roles in ENDPOINT_ROLES.items():
        where = paths[operation]
        marks = " | ".join("yes" if r in roles else "-" for r in ROLES)
        lines.append(f"| `{where['method']} {where['path']}` | {marks} |")
    return "\n".join(lines) + "\n"
