#!/usr/bin/env bash
# The full-size reliability runs; figures to stdout and to reliability-full.json.
# Usage: bash scripts/reliability/run_full.sh [--only crash,outage] [--out FILE]
set -euo pipefail
cd "$(dirname "$0")/../.."
export STRIDE_TEST_POSTGRES_URL=${STRIDE_TEST_POSTGRES_URL:-postgresql+psycopg://postgres@127.0.0.1:5432/test}
exec .venv/bin/python scripts/reliability/run_full.py "$@"
