"""Equivalence: the service's decisions equal the core's (test_service_vs_core.py, the service
fixtures), and the replay's equal the simulation engine's (test_replay_vs_engine.py, in process)."""

from tests.replay.conftest import inprocess  # noqa: F401
from tests.service.conftest import (  # noqa: F401
    api,
    client,
    db_url,
    make_client,
    pg_template,
    pg_url,
    sqlite_template,
    sqlite_url,
)
