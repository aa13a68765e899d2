"""The reliability tests run against a live server process (fixtures in tests/live.py)."""

from tests.live import api, backend, server, server_env  # noqa: F401
