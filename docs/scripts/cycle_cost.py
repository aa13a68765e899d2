"""The cost of one next-arm + reward cycle, in process: CPU time, or instructions (callgrind).

``python docs/scripts/cycle_cost.py [--cycles 300 600] [--players 20] [--callgrind]``

Each run drives the app (``app.main.create_app``, SQLite file, its own lifespan) over httpx's ASGI
transport: an epsilon-greedy experiment over the regression oracle (app.bench's), then
``--players`` players day after day, one next-arm and one reward each. By default it prints the
process CPU time per cycle of the cycles from the first count to the second (the first ones
warm up); CPU time, unlike throughput, does not count the time other processes hold the cores.
With ``--callgrind`` it runs under ``valgrind --tool=callgrind`` once per count and prints the
difference of the instruction totals over the difference of the counts (start-up cancels; slow).
To compare two checkouts, run it from each with ``PYTHONPATH=<checkout>``.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ARMS = [{"name": "A", "value": -0.2}, {"name": "B", "value": -0.1}, {"name": "C", "value": 0.0}]


async def drive(db: Path, cycles: int, players: int, timed_from: int | None = None) -> float:
    """Run ``cycles`` cycles; the process CPU seconds of those from index ``timed_from`` on."""
    import httpx

    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings(database_url=f"sqlite:///{db}", admin_key="cycle-admin", data_dir=db.parent,
                              shed_lag_ms=0))
    admin = {"Authorization": "Bearer cycle-admin"}
    async with (
        app.router.lifespan_context(app),
        httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://x") as c,
    ):
        body = {"name": "cycles", "arms": ARMS, "strategy": {"kind": "egreedy", "epsilon": 0.11},
                "oracle": {"kind": "regression", "lags": 7}, "forced_pulls": 1, "seed": 0}
        exp = (await c.post("/experiments", json=body, headers=admin)).json()
        key = (await c.post(f"/experiments/{exp['id']}/keys", headers=admin)).json()["key"]
        auth = {"Authorization": f"Bearer {key}"}
        start = dt.date(2025, 1, 1)
        cpu0 = 0.0
        for i in range(cycles):
            if i == timed_from:
                cpu0 = time.process_time()
            day, player = divmod(i, players)
            r = await c.post(f"/players/p{player}/next-arm",
                             json={"date": (start + dt.timedelta(days=day)).isoformat()}, headers=auth)
            assert r.status_code == 201, r.text
            steps = 3000 + 97 * (i % 50)
            r = await c.post(f"/players/p{player}/rewards",
                             json={"decision_id": r.json()["decision_id"], "steps": steps}, headers=auth)
            assert r.status_code == 201, r.text
        return time.process_time() - cpu0


def _instructions(cycles: int, players: int, workdir: Path) -> int:
    out = workdir / f"callgrind.{cycles}"
    subprocess.run(
        ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, __file__, "--drive",
         str(cycles), "--players", str(players), "--db", str(workdir / f"stride-{cycles}.db")],
        check=True, capture_output=True, env=os.environ.copy(),
    )
    match = re.search(r"^(?:summary|totals): (\d+)", out.read_text(errors="replace"), re.MULTILINE)
    assert match, "no instruction total in callgrind's output"
    return int(match.group(1))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--cycles", type=int, nargs=2, default=[300, 600])
    p.add_argument("--players", type=int, default=20)
    p.add_argument("--callgrind", action="store_true")
    p.add_argument("--drive", type=int, help=argparse.SUPPRESS)
    p.add_argument("--db", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.drive is not None:
        asyncio.run(drive(args.db, args.drive, args.players))
        return
    low, high = args.cycles
    with tempfile.TemporaryDirectory(prefix="stride-cycles-") as tmp:
        if not args.callgrind:
            cpu = asyncio.run(drive(Path(tmp) / "stride.db", high, args.players, timed_from=low))
            print(f"{cpu / (high - low) * 1e3:.3f} ms CPU per next-arm + reward cycle "
                  f"(cycles {low}-{high}, {args.players} players)")
            return
        ir_low, ir_high = (_instructions(n, args.players, Path(tmp)) for n in (low, high))
    print(f"{(ir_high - ir_low) / (high - low) / 1e6:.3f} M instructions per next-arm + reward cycle "
          f"(cycles {low}-{high}, {args.players} players)")


if __name__ == "__main__":
    main()
