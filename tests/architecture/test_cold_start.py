"""What the service's process start imports: ``import app.main`` in a fresh interpreter loads
none of the modules the service does not need to answer (scipy.stats, matplotlib, dask, the
simulators; the asyncio engine, needed only on PostgreSQL; yaml, only for a YAML experiments
file), so every server start, restart and worker process stays cheap. The CPU figure
itself is a benchmark (docs/benchmarks.md, docs/scripts/cold_start_bench.py), not a test."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY_PACKAGES = {"matplotlib", "dask", "distributed", "pandas", "sim", "hypothesis", "schemathesis"}
HEAVY_MODULES = ("scipy.stats", "sqlalchemy.ext.asyncio", "yaml")


def test_importing_the_service_loads_no_heavy_module() -> None:
    code = "import json, sys; import app.main; print(json.dumps(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          check=True)
    loaded = set(json.loads(done.stdout))
    assert "app.main" in loaded and "scipy.special" in loaded  # the check sees the imports
    heavy = sorted(m for m in loaded if m.split(".")[0] in HEAVY_PACKAGES
                   or any(m == h or m.startswith(h + ".") for h in HEAVY_MODULES))
    assert heavy == []
