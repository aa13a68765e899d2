"""Concurrency: many client threads against a fresh database per test (test_client_threads.py,
the service fixtures) and bursts of simultaneous async callers against a module's live server
(test_async_bursts.py, fixtures in tests/live.py). Both run the service in a uvicorn process."""

from tests.live import backend, server, server_env  # noqa: F401
from tests.service.conftest import db_url, pg_template, pg_url, sqlite_template, sqlite_url  # noqa: F401
