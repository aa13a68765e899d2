"""Concurrency: simultaneous calls against the app served by uvicorn in a thread
(test_threaded_server.py, the service fixtures) and against a live server process
(test_live_server.py, fixtures in tests/live.py)."""

from tests.live import backend, server, server_env  # noqa: F401
from tests.service.conftest import db_url, pg_template, pg_url, sqlite_template, sqlite_url  # noqa: F401
