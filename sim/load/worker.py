"""One generator: its connections, its players, and its share of each phase's schedule."""

from __future__ import annotations

import asyncio
import json
import os
import time
from collections import Counter
from typing import Any
from urllib.parse import urlsplit

from sim.load.options import LoadOptions
from sim.load.pool import Pool
from sim.load.schedule import Schedule

__all__ = ["SHED", "LoadWorker", "Record"]

SHED = (429, 503)


class Record:
    """Raw records of one generator's share of a phase (plain types: they cross processes)."""

    def __init__(self) -> None:
        self.lat: dict[str, list[float]] = {"next_arm": [], "reward": [], "cycle": []}
        self.shed_send: list[float] = []  # 503/429: seconds from the request's send to its answer
        self.shed_intended: list[float] = []  # ... and from the cycle's intended send time
        self.shed_problem_json = 0
        self.send_lag: list[float] = []  # how late cycles started (the generator's own lag)
        self.statuses: Counter[str] = Counter()
        self.problems: Counter[str] = Counter()
        self.examples: dict[str, list[Any]] = {}
        self.scheduled = 0
        self.completed = 0

    def problem(self, status: int, payload: bytes) -> bool:
        try:
            body = json.loads(payload)
        except ValueError:
            body = None
        code = body.get("code") if isinstance(body, dict) else None
        key = f"{status} {code or '(no problem body)'}"
        self.problems[key] += 1
        examples = self.examples.setdefault(key, [])
        if len(examples) < 3:
            examples.append(body if body is not None else payload[:300].decode(errors="replace"))
        return isinstance(body, dict) and body.get("status") == status and "type" in body


_OK, _REFUSED, _LOST = "ok", "refused", "lost"


class LoadWorker:
    """One generator: its own connections and players, and its share of each phase's schedule."""

    def __init__(self, url: str, key: str, options: LoadOptions, index: int = 0, workers: int = 1,
                 tag: str = "") -> None:
        parts = urlsplit(url)
        if parts.scheme != "http" or parts.hostname is None:
            raise ValueError(f"the load generator speaks plain http: {url!r}")
        o = self.o = options
        self.index, self.workers = index, workers

        def share(total: int) -> int:
            return max(1, total // workers + (1 if index < total % workers else 0))

        self.max_in_flight = share(o.max_in_flight)
        self.schedule = Schedule(share(o.players), f"L{tag}w{index}")
        self.pool = Pool(parts.hostname, parts.port or 80, key, share(o.connections))

    def close(self) -> None:
        self.pool.close()

    async def run_phase(self, rate: float, seconds: float, t0: float, grace: float) -> dict[str, Any]:
        """Send cycles ``index, index + workers, ...`` of the schedule ``t0 + i / rate`` (the
        monotonic clock, shared by processes) of ``int(rate * seconds)`` cycles; wait up to
        ``grace`` s after the last for stragglers, then cut them off."""
        rec = Record()
        n = max(1, int(rate * seconds))
        # Enough warm connections for the rate at ~20 ms a request, spread over the workers.
        await self.pool.warm(max(4, min(64, int(rate / self.workers * 0.02 * 2) + 4)))
        cpu0 = time.process_time()
        tasks: set[asyncio.Task[None]] = set()
        for i in range(self.index, n, self.workers):
            intended = t0 + i / rate
            delay = intended - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            rec.scheduled += 1
            if len(tasks) >= self.max_in_flight:
                rec.statuses["client_overflow"] += 1  # bounded memory: the cycle is counted as failed
                continue
            task = asyncio.create_task(self._cycle(rec, i, intended))
            tasks.add(task)
            task.add_done_callback(tasks.discard)
        send_end = time.monotonic()
        if tasks:
            _, pending = await asyncio.wait(set(tasks), timeout=grace)
            if pending:
                rec.statuses["unfinished"] += len(pending)
                for t in pending:
                    t.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
        end = time.monotonic()
        return {
            "scheduled": rec.scheduled, "completed": rec.completed, "lat": rec.lat,
            "shed_send": rec.shed_send, "shed_intended": rec.shed_intended,
            "shed_problem_json": rec.shed_problem_json, "send_lag": rec.send_lag,
            "statuses": dict(rec.statuses), "problems": dict(rec.problems), "examples": rec.examples,
            "t0": t0, "send_end": send_end, "end": end, "cpu_s": time.process_time() - cpu0,
            "players": self.schedule.slots, "retired_players": self.schedule.retired,
            "connections_opened": self.pool.opened, "pid": os.getpid(),
        }

    async def _call(self, rec: Record, kind: str, path: str, body: bytes, since: float) -> tuple[str, Any]:
        try:
            conn = await asyncio.wait_for(self.pool.acquire(), self.o.timeout)
        except TimeoutError:
            # Never sent: every connection was busy for the whole timeout (a client-side queue).
            rec.statuses["client_queue_timeout"] += 1
            return _LOST, None
        except OSError as exc:
            rec.statuses[f"connect_{type(exc).__name__}"] += 1
            return _LOST, None
        sent = time.monotonic()
        reusable = False
        try:
            status, payload = await asyncio.wait_for(conn.request("POST", path, body), self.o.timeout)
            reusable = True
        except TimeoutError:
            rec.statuses["timeout"] += 1
            return _LOST, None
        except (OSError, EOFError, ValueError, asyncio.LimitOverrunError) as exc:  # EOFError: IncompleteRead
            rec.statuses[type(exc).__name__] += 1
            return _LOST, None
        finally:
            self.pool.release(conn, reusable)
        now = time.monotonic()
        rec.statuses[str(status)] += 1
        if status >= 400:
            is_problem = rec.problem(status, payload)
            if status in SHED:
                rec.shed_send.append(now - sent)
                rec.shed_intended.append(now - since)
                rec.shed_problem_json += is_problem
            return _REFUSED, status
        rec.lat[kind].append(now - since)
        return _OK, payload

    async def _cycle(self, rec: Record, i: int, intended: float) -> None:
        visit = self.schedule.take()
        rec.send_lag.append(time.monotonic() - intended)
        reusable = False
        try:
            outcome, answer = await self._call(rec, "next_arm", f"/players/{visit.player}/next-arm",
                                               b'{"date":"%s"}' % visit.date.encode(), intended)
            # A shed request did nothing, so the player is still in a known state; any other
            # refusal (or no answer) retires it.
            reusable = outcome == _OK or answer in SHED
            if outcome != _OK:
                return
            dec = json.loads(answer)
            start = time.monotonic()
            steps = 4000 + 1500 * int(dec["arm"]["index"]) + (i * 7919) % 3000
            outcome, answer = await self._call(
                rec, "reward", f"/players/{visit.player}/rewards",
                b'{"decision_id":"%s","steps":%d}' % (dec["decision_id"].encode(), steps), start)
            reusable = outcome == _OK or answer in SHED
            if outcome == _OK:
                rec.completed += 1
                rec.lat["cycle"].append(time.monotonic() - intended)
        finally:  # also when cut off (cancelled): then reusable is False
            self.schedule.done(visit, reusable)
