"""A TypeScript game backend on Node.js drives the live service over loopback HTTP.

Its types are generated from the served ``/openapi.json`` by openapi-typescript (with
``--default-non-nullable false``: by default a request property that has a ``default`` becomes
required, so plain bodies such as a reward without ``replace`` would not compile), its calls go
through openapi-fetch, and strict ``tsc`` (typescript/tsconfig.json) compiles it before node runs
it. The program (typescript/backend.ts) creates an experiment with the admin key, mints a client
key, plays 70 days for two players, follows each player's history pages to the end and parses two
problem answers; this test reads its JSON summary and checks it against the server with httpx.

The packages are pinned in typescript/package.json and package-lock.json and installed with
``npm ci`` into typescript/node_modules (ignored by git) when it is missing or older than the
lockfile, under a file lock so that parallel workers do not race. Without ``node`` or ``npm`` on
PATH the test is skipped with the reason (``pytest -rs`` prints it); a failing install fails it.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import pytest

from sim.harness.server import ServerProcess

TS = Path(__file__).with_name("typescript")
NODE = shutil.which("node")
NPM = shutil.which("npm")
DAYS = 70
PLAYERS = ("runner-1", "walker-2")
ANSI = re.compile(r"\x1b\[[0-9;]*m")

pytestmark = pytest.mark.skipif(
    NODE is None or NPM is None,
    reason=f"the TypeScript client test needs Node.js 20+ and npm on PATH (node: {NODE}, npm: {NPM})",
)


def _steps(player: int, day: int, arm: int) -> int:
    """The steps backend.ts posts (its stepsOf)."""
    return 4000 + 900 * arm + 37 * day + 500 * player


def _run(cmd: list[str | Path], *, cwd: Path, timeout: float, env: dict[str, str] | None = None,
         ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "NO_COLOR": "1", "FORCE_COLOR": "0", **(env or {})}, check=False)


def _output(result: subprocess.CompletedProcess[str]) -> str:
    return f"exit {result.returncode}\n{result.stdout}{result.stderr}"


def _stale(modules: Path) -> bool:
    stamp = modules / ".package-lock.json"  # npm's record of what it installed
    return not stamp.is_file() or (TS / "package-lock.json").stat().st_mtime > stamp.stat().st_mtime


@pytest.fixture(scope="session")
def node_modules() -> Path:
    """typescript/node_modules as package-lock.json pins it (npm ci when missing or stale)."""
    assert NODE is not None and NPM is not None
    version = _run([NODE, "--version"], cwd=TS, timeout=30).stdout.strip()
    major = int(version.lstrip("v").split(".")[0])
    if major < 20:
        pytest.skip(f"the TypeScript client test needs Node.js 20+ (found {version})")
    modules = TS / "node_modules"
    with open(TS / ".npm-install.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _stale(modules):
            result = _run([NPM, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=TS, timeout=600)
            assert result.returncode == 0, f"npm ci in {TS} failed:\n{_output(result)}"
            (modules / ".package-lock.json").touch()
    return modules


@pytest.fixture(scope="module")
def backend(node_modules: Path, stride_server: ServerProcess, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """backend.ts with the types generated from the live document, compiled by strict tsc; the
    emitted ES module's path."""
    assert NODE is not None
    work = tmp_path_factory.mktemp("typescript")
    generated = _run([NODE, (node_modules / ".bin" / "openapi-typescript").resolve(),
                      f"{stride_server.url}/openapi.json", "--default-non-nullable", "false",
                      "-o", work / "stride.ts"], cwd=work, timeout=120)
    lines = [ANSI.sub("", line).strip() for line in (generated.stdout + generated.stderr).splitlines()]
    noise = [line for line in lines if line and not line.startswith(("✨ openapi-typescript", "🚀 "))]
    assert generated.returncode == 0 and not noise, f"openapi-typescript:\n{_output(generated)}"

    # The generated types are a .ts module of the program, so that tsc checks them as strictly
    # as the program (skipLibCheck skips only the packages' declarations).
    shutil.copy(TS / "backend.ts", work / "backend.ts")
    (work / "node_modules").symlink_to(node_modules, target_is_directory=True)
    (work / "package.json").write_text(json.dumps({"type": "module"}))
    (work / "tsconfig.json").write_text(json.dumps({
        "extends": str(TS / "tsconfig.json"),
        "compilerOptions": {"rootDir": ".", "outDir": "out"},
        "files": ["backend.ts", "stride.ts"],
    }))
    compiled = _run([NODE, node_modules / "typescript" / "bin" / "tsc", "-p", work / "tsconfig.json"],
                    cwd=work, timeout=300)
    assert compiled.returncode == 0 and not compiled.stdout.strip(), f"tsc (strict):\n{_output(compiled)}"
    return work / "out" / "backend.js"


def _call(http: httpx.Client, method: str, url: str, **kwargs: Any) -> httpx.Response:
    """The answer, sent again after Retry-After while it is 429 or 503 (refused before any work)."""
    for _ in range(20):
        response = http.request(method, url, **kwargs)
        if response.status_code not in (429, 503):
            return response
        time.sleep(min(float(response.headers.get("retry-after", "1")), 5.0))
    return response


def _history(http: httpx.Client, player: str) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    after: int | None = 0
    while after is not None:
        page = _call(http, "GET", f"/players/{player}/history", params={"after_day": after, "limit": 500})
        assert page.status_code == 200, page.text
        items += page.json()["items"]
        after = page.json()["next_after_day"]
    return items


@pytest.mark.slow
def test_typescript_backend_plays_seventy_days(backend: Path, stride_server: ServerProcess) -> None:
    assert NODE is not None
    run = _run([NODE, backend, stride_server.url], cwd=backend.parent, timeout=300,
               env={"STRIDE_ADMIN_KEY": stride_server.admin_key})
    assert run.returncode == 0, f"node backend.js:\n{_output(run)}"
    summary = json.loads(run.stdout.strip().splitlines()[-1])

    # The bodies left every defaulted property out; the server applied its defaults.
    assert summary["strategy"] == {"kind": "thompson", "scale": 1.0, "min_pulls": 2}
    assert summary["ucbt_strategy"] == {"kind": "ucbt", "confidence": 0.99, "normal_beyond_df": 200, "min_pulls": 2}
    assert summary["oracle"]["kind"] == "regression" and summary["oracle"]["lags"] == 7
    assert summary["forced_pulls"] == 1
    assert isinstance(summary["retried"], int)  # 429 / 503 answers sent again (a loaded machine)
    assert summary["problems"] == [
        {"status": 422, "code": "validation_error", "locs": [["body", "steps"]]},
        {"status": 409, "code": "reward_conflict"},
    ]
    assert sorted(summary["players"]) == sorted(PLAYERS)
    for player in PLAYERS:
        seen = summary["players"][player]
        assert (seen["decisions"], seen["rewarded"], seen["latest_day"], seen["history_items"]) == (DAYS,) * 4
        assert seen["history_pages"] == 3  # pages of 30: 30 + 30 + 10

    # What the server holds, read with its own client key.
    experiment_id = summary["experiment_id"]
    with httpx.Client(base_url=stride_server.url, timeout=30,
                      headers={"Authorization": f"Bearer {stride_server.admin_key}"}) as admin:
        stored = _call(admin, "GET", f"/experiments/{experiment_id}")
        assert stored.status_code == 200 and stored.json()["strategy"] == summary["strategy"], stored.text
        minted = _call(admin, "POST", f"/experiments/{experiment_id}/keys", json={"label": "cross-check"})
        assert minted.status_code == 201, minted.text
    with httpx.Client(base_url=stride_server.url, timeout=30,
                      headers={"Authorization": f"Bearer {minted.json()['key']}"}) as game:
        for i, player in enumerate(PLAYERS):
            items = _history(game, player)
            assert [item["day"] for item in items] == list(range(1, DAYS + 1))
            assert all(item["steps"] == _steps(i, item["day"], item["arm"]["index"]) for item in items)
            assert sum(item["steps"] for item in items) == summary["players"][player]["steps_total"]
            assert Counter(item["arm"]["name"] for item in items) == summary["players"][player]["arms"]
            held = _call(game, "GET", f"/players/{player}").json()
            assert (held["decisions"], held["rewarded"], held["latest_day"]) == (DAYS, DAYS, DAYS)
