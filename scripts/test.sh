#!/usr/bin/env bash
# Installs the project and runs the test suite (what CI runs). Extra arguments go to pytest, e.g.
# -m "not slow" for the fast tier. pytest runs on every core (pytest-xdist; STRIDE_TEST_WORKERS
# sets the number, 0 runs in one process), each test module on one worker so that its module
# fixtures (live servers, replayed experiments) are built once, and prints the 25 slowest tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
# The PostgreSQL tests need the local server; start it if it is installed and down.
if command -v pg_ctlcluster >/dev/null 2>&1 && ! pg_isready -q -h 127.0.0.1 -p 5432 2>/dev/null; then
  pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -n 1)" main start || true
  for _ in $(seq 1 30); do pg_isready -q -h 127.0.0.1 -p 5432 && break; sleep 1; done
fi
# The suite starts about a hundred Python processes (servers, workers, CLIs); with bytecode caching
# off (PYTHONDONTWRITEBYTECODE) each would compile the project's own modules again.
unset PYTHONDONTWRITEBYTECODE
export STRIDE_TEST_POSTGRES_URL=${STRIDE_TEST_POSTGRES_URL:-postgresql+psycopg://postgres@127.0.0.1:5432/test}
.venv/bin/ruff check app sim tests docs/scripts
.venv/bin/mypy app
set +e
.venv/bin/python -m pytest -n "${STRIDE_TEST_WORKERS:-auto}" --dist loadscope --durations=25 "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: failing on purpose" >&2
  exit 1
fi
exit "$rc"
