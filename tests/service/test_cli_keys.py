"""The command line makes keys of every role (python -m app.cli create-key), each working as its
role, recorded in the audit log as the command line's; and the roles table of docs/service.md is
the one app.api.roles generates (python -m app.cli roles)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app import cli
from app.settings import Settings
from tests.service.conftest import ADMIN, Api, assert_problem

SERVICE_MD = Path(__file__).resolve().parents[2] / "docs" / "service.md"


def _create(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], db_url: str, *args: str) -> tuple[int, str]:
    monkeypatch.setattr(cli, "get_settings", lambda: Settings(database_url=db_url, experiments_file=None))
    code = cli.main(["create-key", *args])
    out = capsys.readouterr()
    return code, (out.out.strip().splitlines()[-1] if code == 0 else out.err)


def test_create_key_of_every_role(make_client: Callable[..., TestClient], db_url: str,
                                  monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    api = Api(make_client())
    one, two = api.create_experiment()["id"], api.create_experiment()["id"]
    keys: dict[str, str] = {}
    for role, extra in (("admin", []), ("manager", ["--experiment", str(one)]),
                        ("analyst", []), ("client", ["--experiment", str(one)])):
        code, key = _create(monkeypatch, capsys, db_url, "--role", role, "--label", f"cli {role}", *extra)
        assert code == 0, key
        keys[role] = key
    h = {role: {"Authorization": f"Bearer {k}"} for role, k in keys.items()}
    for role in keys:
        me = api.c.get("/key", headers=h[role]).json()
        assert me["role"] == role and me["label"] == f"cli {role}"
    assert api.c.post("/experiments", json={"name": "x"}, headers=h["admin"]).status_code == 422  # admin: allowed
    assert [e["id"] for e in api.c.get("/experiments", headers=h["analyst"]).json()["items"]] == [one, two]
    assert api.c.get(f"/experiments/{two}", headers=h["manager"]).status_code == 404
    assert api.next_arm(h["client"], "p1", "2024-03-01").status_code == 201
    audit = api.c.get(f"/experiments/{one}/audit", headers=ADMIN).json()["items"]
    assert [(i["key_id"], i["role"], i["action"]) for i in audit[-2:]] == [
        ("cli", "admin", "key.create"), ("cli", "admin", "key.create")]

    code, _ = _create(monkeypatch, capsys, db_url, "--role", "analyst", "--expires-at", "2000-01-01T00:00:00+00:00")
    assert code == 1
    for bad in (["--role", "manager"], ["--role", "admin", "--experiment", str(one)],
                ["--role", "analyst", "--expires-at", "tomorrow"]):
        assert _create(monkeypatch, capsys, db_url, *bad)[0] == 2, bad
    assert _create(monkeypatch, capsys, db_url, "--role", "client", "--experiment", "999")[0] == 1
    code, key = _create(monkeypatch, capsys, db_url, "--role", "analyst", "--experiment", str(two),
                        "--expires-at", "2999-01-01T00:00:00+00:00")
    assert code == 0
    me = api.c.get("/key", headers={"Authorization": f"Bearer {key}"}).json()
    assert me["experiment_id"] == two and me["expires_at"].startswith("2999-01-01")
    assert_problem(api.c.get(f"/experiments/{one}", headers={"Authorization": f"Bearer {key}"}), 404,
                   "experiment_not_found")


def test_the_roles_table_in_the_docs_is_current(tmp_path: Path) -> None:
    table = cli.roles_text(Settings())
    text = SERVICE_MD.read_text(encoding="utf-8")
    assert cli.with_roles_table(text, table) == text, "docs/service.md is out of date: run `python -m app.cli roles`"
    assert "| `PATCH /experiments/{experiment_id}` | yes | yes | - | - |" in table
    copy = tmp_path / "service.md"
    copy.write_text(text.replace("| `GET /key` | yes | yes | yes | yes |\n", ""), encoding="utf-8")
    assert cli.main(["roles", "--docs", str(copy)]) == 0
    assert copy.read_text(encoding="utf-8") == text


def test_roles_table_markers_are_required() -> None:
    with pytest.raises(ValueError, match="roles table"):
        cli.with_roles_table("no markers", "| x |\n")


