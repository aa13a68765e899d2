"""Command line: ``python -m app.cli {migrate,create-key,create-admin-key,revoke-key,load-experiments,bootstrap-demo,openapi,roles}``.

Writes made here are recorded in the audit log with key id ``cli`` and role admin."""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
from pathlib import Path

from app.db import Database
from app.db.migrate import upgrade_head
from app.schemas.experiments import ExperimentCreate
from app.services import audit
from app.services import experiments as experiments_service
from app.services import keys as keys_service
from app.services.audit import CLI, Actor
from app.services.errors import ServiceError
from app.settings import Settings, get_settings

DEMO_EXPERIMENT = {
    "name": "demo",
    "description": "The paper's three interventions; epsilon-greedy over the regression oracle. "
    "Virtual calendar: any dates are accepted, so a 70-day study can be walked through at once.",
    "arms": [
        {"name": "A", "value": -0.2, "description": "intervention A"},
        {"name": "B", "value": -0.1, "description": "intervention B"},
        {"name": "C", "value": 0.0, "description": "intervention C"},
    ],
    "strategy": {"kind": "egreedy", "epsilon": 0.11},
    "oracle": {"kind": "regression", "lags": 7},
    "forced_pulls": 1,
    "seed": 0,
    "calendar": "virtual",
}


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _db(settings: Settings) -> Database:
    return Database(settings.database_url, settings)


def cmd_migrate(settings: Settings, _: argparse.Namespace) -> int:
    upgrade_head(settings.database_url)
    print("database at migrations head")
    return 0


CLI_ACTOR = Actor(CLI, "admin")


def cmd_create_key(settings: Settings, args: argparse.Namespace) -> int:
    role, experiment_id = args.role, args.experiment
    if role == "admin" and experiment_id is not None:
        print("an admin key belongs to no experiment: leave out --experiment", file=sys.stderr)
        return 2
    if role in ("manager", "client") and experiment_id is None:
        print(f"a {role} key belongs to one experiment: give --experiment ID", file=sys.stderr)
        return 2
    expires_at = None
    if args.expires_at is not None:
        try:
            expires_at = dt.datetime.fromisoformat(args.expires_at)
        except ValueError:
            expires_at = None
        if expires_at is None or expires_at.tzinfo is None:
            print("--expires-at needs a UTC offset, e.g. 2027-01-01T00:00:00+00:00", file=sys.stderr)
            return 2
    db = _db(settings)
    try:
        with db.transaction() as session:
            if experiment_id is not None:
                experiments_service.require_experiment(session, experiment_id)
            created = keys_service.create_key(
                session, role, experiment_id, args.label, _now(), expires_at=expires_at, actor=CLI_ACTOR
            )
    except ServiceError as exc:
        print(exc.detail, file=sys.stderr)
        return 1
    finally:
        db.dispose()
    scope = "every experiment" if experiment_id is None else f"experiment {experiment_id}"
    until = f", expires {expires_at.isoformat()}" if expires_at else ""
    print(f"{role} key for {scope} (shown once, stored hashed; id {created.id}{until}):\n{created.key}")
    return 0


def cmd_create_admin_key(settings: Settings, args: argparse.Namespace) -> int:
    args.role, args.experiment, args.expires_at = "admin", None, None
    return cmd_create_key(settings, args)


def cmd_revoke_key(settings: Settings, args: argparse.Namespace) -> int:
    from app.repositories import experiments as repo

    db = _db(settings)
    with db.transaction() as session:
        row = repo.get_key(session, args.key_id)
        if row is None:
            print(f"no key {args.key_id}", file=sys.stderr)
            return 1
        now = _now()
        changed = repo.revoke_key(session, args.key_id, now)
        audit.record(session, CLI_ACTOR, now, "key.revoke", row.experiment_id, args.key_id, changed=changed,
                     role=row.role)
    db.dispose()
    print(f"revoked {args.key_id}")
    return 0


def cmd_load_experiments(settings: Settings, args: argparse.Namespace) -> int:
    db = _db(settings)
    with db.transaction() as session:
        for exp, outcome in experiments_service.load_experiments_file(session, Path(args.file), _now(), CLI_ACTOR):
            print(f"{exp.name}: id {exp.id}, version {exp.version} ({outcome})")
    db.dispose()
    return 0


def _admin_key(settings: Settings, db: Database) -> tuple[str, str]:
    """The admin key and where it comes from: STRIDE_ADMIN_KEY, else a key kept in the data folder
    (generated on first use and stored hashed in the database, so it survives restarts)."""
    if settings.admin_key is not None and settings.admin_key.get_secret_value():
        return settings.admin_key.get_secret_value(), "STRIDE_ADMIN_KEY"
    path = settings.data_dir / "admin_key"
    with db.transaction() as session:
        if path.exists():
            key = path.read_text().strip()
            keys_service.register_admin_key(session, key, "demo admin key", _now())
        else:
            key = keys_service.create_key(session, "admin", None, "demo admin key", _now()).key
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(key + "\n")
    return key, str(path)


def cmd_bootstrap_demo(settings: Settings, args: argparse.Namespace) -> int:
    upgrade_head(settings.database_url)
    db = _db(settings)
    admin_key, admin_source = _admin_key(settings, db)
    with db.transaction() as session:
        exp, outcome = experiments_service.upsert_experiment(
            session, ExperimentCreate.model_validate(DEMO_EXPERIMENT), _now(), CLI_ACTOR
        )
        client = keys_service.create_key(session, "client", exp.id, "demo client key", _now())
    db.dispose()
    base = args.base_url.rstrip("/")
    auth = shlex.quote(f"Authorization: Bearer {client.key}")
    today = dt.datetime.now(dt.UTC).date().isoformat()
    next_arm = (
        f"curl -sS -X POST {base}/players/player-1/next-arm -H {auth} "
        f"-H 'Content-Type: application/json' -d '{{\"date\": \"{today}\"}}'"
    )
    extract = "python3 -c 'import json,sys; print(json.load(sys.stdin)[\"decision_id\"])'"
    reward = (
        f"DECISION=$({next_arm} | {extract})\n  "
        f"curl -sS -X POST {base}/players/player-1/rewards -H {auth} -H 'Content-Type: application/json' "
        f"-d \"{{\\\"decision_id\\\": \\\"$DECISION\\\", \\\"steps\\\": 6500}}\""
    )
    print(
        f"Stride demo ({settings.database_url})\n"
        f"  experiment: {exp.name} (id {exp.id}, version {exp.version}, {outcome})\n"
        f"  admin key ({admin_source}): {admin_key}\n"
        f"  client key (new, experiment {exp.id}): {client.key}\n"
        f"\nOnce the server is up ({base}), ask for player-1's intervention today:\n\n  {next_arm}\n"
        f"\nand post the day's steps for that decision (the same call again answers the same decision):\n\n  {reward}\n"
        f"\nAPI docs: {base}/docs\n",
        flush=True,
    )
    return 0


def openapi_text(settings: Settings) -> str:
    """The OpenAPI document the app serves at /openapi.json, as written to docs/openapi.json."""
    from app.main import create_app

    return json.dumps(create_app(settings).openapi(), indent=2, ensure_ascii=False) + "\n"


def cmd_openapi(settings: Settings, args: argparse.Namespace) -> int:
    text = openapi_text(settings)
    if args.output == "-":
        sys.stdout.write(text)
    else:
        Path(args.output).write_text(text, encoding="utf-8")
        print(f"wrote {args.output}")
    return 0


ROLES_START, ROLES_END = "<!-- roles table: python -m app.cli roles -->", "<!-- end of roles table -->"


def roles_text(settings: Settings) -> str:
    """The endpoint x role table (app.api.roles) as docs/service.md includes it."""
    from app.api.roles import roles_markdown

    doc = json.loads(openapi_text(settings))
    paths = {op["operationId"]: {"method": method.upper(), "path": path}
             for path, ops in doc["paths"].items() for method, op in ops.items()}
    return roles_markdown(paths)


def with_roles_table(markdown: str, table: str) -> str:
    """``markdown`` with the text between the roles table's markers replaced by ``table``."""
    head, start, rest = markdown.partition(ROLES_START)
    _, end, tail = rest.partition(ROLES_END)
    if not start or not end:
        raise ValueError(f"no {ROLES_START} ... {ROLES_END} section")
    return f"{head}{ROLES_START}\n{table}{ROLES_END}{tail}"


def cmd_roles(settings: Settings, args: argparse.Namespace) -> int:
    table = roles_text(settings)
    if args.docs == "-":
        sys.stdout.write(table)
        return 0
    path = Path(args.docs)
    path.write_text(with_roles_table(path.read_text(encoding="utf-8"), table), encoding="utf-8")
    print(f"wrote the roles table into {args.docs}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m app.cli", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("migrate", help="alembic upgrade head").set_defaults(func=cmd_migrate)
    p = sub.add_parser("create-key", help="store a new key of any role (hashed) and print it once")
    p.add_argument("--role", required=True, choices=keys_service.ROLES)
    p.add_argument("--experiment", type=int, default=None,
                   help="the experiment the key belongs to (manager, client: required; analyst: omit for all)")
    p.add_argument("--label", default=None)
    p.add_argument("--expires-at", default=None, help="ISO 8601 with a UTC offset; default: never")
    p.set_defaults(func=cmd_create_key)
    p = sub.add_parser("create-admin-key", help="store a new admin key (hashed) and print it once")
    p.add_argument("--label", default=None)
    p.set_defaults(func=cmd_create_admin_key)
    p = sub.add_parser("revoke-key", help="revoke any key by id")
    p.add_argument("key_id")
    p.set_defaults(func=cmd_revoke_key)
    p = sub.add_parser("load-experiments", help="create or update experiments from a JSON/YAML file")
    p.add_argument("file")
    p.set_defaults(func=cmd_load_experiments)
    p = sub.add_parser("bootstrap-demo", help="migrate, ensure the demo experiment, print keys and a curl example")
    p.add_argument("--base-url", default="http://127.0.0.1:8000")
    p.set_defaults(func=cmd_bootstrap_demo)
    p = sub.add_parser("openapi", help="write the OpenAPI document the app serves (default: docs/openapi.json)")
    p.add_argument("--output", default="docs/openapi.json", help="a file, or - for standard output")
    p.set_defaults(func=cmd_openapi)
    p = sub.add_parser("roles", help="write the endpoint x role table into docs/service.md")
    p.add_argument("--docs", default="docs/service.md", help="the Markdown file, or - for standard output")
    p.set_defaults(func=cmd_roles)
    args = parser.parse_args(argv)
    return int(args.func(get_settings(), args))


if __name__ == "__main__":
    raise SystemExit(main())
