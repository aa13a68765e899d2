"""The shared launcher and temporary databases: a process killed with SIGKILL starts again on the
same port, its temporary folder goes at close, and a temporary PostgreSQL database is dropped."""

from __future__ import annotations

import os

import httpx
import psycopg
import pytest

from sim.harness.postgres import conninfo, temporary_database, unavailable
from sim.harness.server import ServerError, ServerProcess, UvicornProcess


def test_a_killed_server_restarts_on_the_same_port_and_close_removes_its_folder() -> None:
    server = UvicornProcess("sim.bench.baseline:app", ready_path="/item")
    with server:
        port, first = server.port, server.pid
        assert httpx.get(server.url + "/item").json()["name"] == "baseline"
        workdir = server.workdir
        server.kill()
        assert server.proc is not None and server.proc.poll() is not None
        server.start()
        assert server.port == port and server.pid != first and server.starts == 2
        assert httpx.get(server.url + "/item").status_code == 200
        assert server.sample().processes >= 1 and server.rss_kib() > 0
    assert not workdir.exists() and server.pids() == []


def test_only_loopback_servers_are_started() -> None:
    with pytest.raises(ValueError, match="loopback"):
        UvicornProcess("sim.bench.baseline:app", host="0.0.0.0")


def test_a_server_that_cannot_start_says_why() -> None:
    with pytest.raises(ServerError, match="exited"):
        UvicornProcess("sim.bench.no_such_module:app", ready_path=None, startup_timeout=30).start()


@pytest.mark.slow
def test_the_service_on_temporary_sqlite_is_migrated_and_ready() -> None:
    with ServerProcess() as server:
        assert server.backend == "sqlite"
        assert httpx.get(server.url + "/readyz").status_code == 200
        r = httpx.get(server.url + "/experiments", headers={"Authorization": f"Bearer {server.admin_key}"})
        assert r.status_code == 200 and r.json()["items"] == []


@pytest.mark.postgres
def test_a_temporary_postgres_database_is_created_and_dropped() -> None:
    url = os.environ.get("STRIDE_TEST_POSTGRES_URL")
    reason = unavailable(url)
    if reason is not None:
        pytest.skip(reason)
    assert url is not None
    with temporary_database(url, "stride_harness") as db:
        name = db.rsplit("/", 1)[1]
        assert name.startswith("stride_harness_")
        with psycopg.connect(conninfo(db)) as conn:
            assert conn.execute("SELECT current_database()").fetchone() == (name,)
    with psycopg.connect(conninfo(url)) as conn:
        assert conn.execute("SELECT 1 FROM pg_database WHERE datname = %s", (name,)).fetchone() is None
