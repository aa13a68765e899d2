"""A minimal asyncio HTTP/1.1 keep-alive client, for load that must cost the client little CPU.

One request at a time per connection; the answer's body is read by its Content-Length (the
service always sends one). Used by the service benchmark and the load generator, where httpx's
per-request cost would take a large share of the CPU the server needs.
"""

from __future__ import annotations

import asyncio

__all__ = ["Connection"]


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, auth: str | None) -> None:
        self.reader, self.writer = reader, writer
        self.auth = f"Authorization: Bearer {auth}\r\n" if auth else ""

    @classmethod
    async def open(cls, port: int, auth: str | None = None, host: str = "127.0.0.1") -> Connection:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer, auth)

    async def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, bytes]:
        head = f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{self.auth}"
        if body is not None:
            head += f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n"
        self.writer.write(head.encode() + b"\r\n" + (body or b""))
        raw = await self.reader.readuntil(b"\r\n\r\n")
        status = int(raw[9:12])
        length = 0
        for line in raw.split(b"\r\n")[1:]:
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
                break
        payload = await self.reader.readexactly(length) if length else b""
        return status, payload

    def close(self) -> None:
        self.writer.close()
