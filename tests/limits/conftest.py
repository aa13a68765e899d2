"""Limits: the middleware on a small app of its own (test_middleware.py), and the service's limits
over real HTTP against a live server process (test_live_limits.py, fixtures in tests/live.py)."""

from tests.live import api, backend, server, server_env  # noqa: F401
