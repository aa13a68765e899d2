"""Migrations: the schema they build (test_schema.py, on empty SQLite and PostgreSQL databases),
every step with data present and a live server (test_live_migrations.py), and the decisions'
distribution columns with data present (test_distribution_columns.py)."""

from tests.service.conftest import pg_empty_url, pg_template  # noqa: F401
