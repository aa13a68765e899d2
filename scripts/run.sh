#!/usr/bin/env bash
# Installs, migrates and starts the service on SQLite with a demo experiment; prints the admin
# key, a fresh client key and a curl example. Override with STRIDE_HOST, STRIDE_PORT and any
# STRIDE_* setting (e.g. STRIDE_DATABASE_URL=postgresql+psycopg://... for PostgreSQL).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
export STRIDE_DATABASE_URL=${STRIDE_DATABASE_URL:-sqlite:///./data/stride.db}
host=${STRIDE_HOST:-127.0.0.1}
port=${STRIDE_PORT:-8000}
.venv/bin/alembic upgrade head
.venv/bin/python -m app.cli bootstrap-demo --base-url "http://${host}:${port}"
exec .venv/bin/uvicorn app.main:app --host "$host" --port "$port"
