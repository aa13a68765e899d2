"""The generator's pool of keep-alive connections."""

from __future__ import annotations

import asyncio
import time
from collections import deque

from sim.harness.http import Connection

__all__ = ["Pool"]


class Pool:
    """Keep-alive connections (``sim.harness.http.Connection``), one request at a time each, at most
    ``size``; a new one is opened only when none is idle. Reuse is FIFO (the connection idle
    longest goes next), so requests spread over every open connection, and so over every worker
    of a multi-worker server (the kernel hands each connection to one worker); one idle longer
    than ``IDLE_S`` is replaced (uvicorn closes a connection idle for 5 s)."""

    IDLE_S = 3.0

    def __init__(self, host: str, port: int, key: str, size: int) -> None:
        self.host, self.port, self.key, self.size = host, port, key, size
        self._sem = asyncio.Semaphore(size)
        self._idle: deque[tuple[Connection, float]] = deque()
        self.opened = 0

    async def warm(self, n: int) -> None:
        """Open up to ``n`` connections now (so the first requests spread over the workers)."""
        n = min(n, self.size) - len(self._idle)
        conns = await asyncio.gather(*(self.acquire() for _ in range(max(0, n))))
        for conn in conns:
            self.release(conn, True)

    async def acquire(self) -> Connection:
        await self._sem.acquire()
        try:
            now = time.monotonic()
            while self._idle:
                conn, last = self._idle.popleft()
                if now - last < self.IDLE_S:
                    return conn
                conn.close()
            reader, writer = await asyncio.open_connection(self.host, self.port)
            self.opened += 1
            return Connection(reader, writer, self.key)
        except BaseException:
            self._sem.release()
            raise

    def release(self, conn: Connection, reusable: bool) -> None:
        if reusable:
            self._idle.append((conn, time.monotonic()))
        else:
            conn.close()
        self._sem.release()

    def close(self) -> None:
        for conn, _ in self._idle:
            conn.close()
        self._idle.clear()
