"""A lean keep-alive HTTP/1.1 client for the load driver: asyncio streams + httptools' response parser, a pool of
idle connections, no TLS, no redirects. httpx's async client costs ~8 ms of CPU per request here, more than the
server under test, so on a 2-core machine it would measure itself."""
from __future__ import annotations

import asyncio
import json
import time

import httptools


class Response:
    def __init__(self) -> None:
        self.status_code = 0
        self.body = bytearray()
        self.done = False

    def json(self):
        return json.loads(self.body)

    # httptools parser callbacks
    def on_body(self, data: bytes) -> None:
        self.body += data

    def on_message_complete(self) -> None:
        self.done = True


class Client:
    """``await Client(host, port).request("GET", "/path")`` -> Response; at most ``max_connections`` open."""

    # uvicorn closes a keep-alive connection after 5 s idle; one idle this long is not reused
    MAX_IDLE_S = 3.0

    def __init__(self, host: str, port: int, max_connections: int = 64, timeout_s: float = 10.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s
        self._idle: list[tuple[asyncio.StreamReader, asyncio.StreamWriter, float]] = []
        self._slots = asyncio.Semaphore(max_connections)

    async def _connection(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        while self._idle:
            reader, writer, since = self._idle.pop()
            if time.monotonic() - since < self.MAX_IDLE_S:
                return reader, writer
            writer.close()
        return await asyncio.open_connection(self.host, self.port)

    async def request(self, method: str, path: str, body: bytes = b"", content_type: str = "application/json"):
        async with self._slots:
            conn = await self._connection()
            try:
                resp = await asyncio.wait_for(self._exchange(conn, method, path, body, content_type), self.timeout_s)
            except BaseException:
                conn[1].close()
                raise
            self._idle.append((*conn, time.monotonic()))
            return resp

    async def _exchange(self, conn, method: str, path: str, body: bytes, content_type: str) -> Response:
        reader, writer = conn
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
        if body or method == "POST":
            head += f"Content-Type: {content_type}\r\nContent-Length: {len(body)}\r\n"
        writer.write(head.encode() + b"\r\n" + body)
        resp = Response()
        parser = httptools.HttpResponseParser(resp)
        while not resp.done:
            data = await reader.read(65536)
            if not data:
                raise ConnectionError("server closed the connection")
            parser.feed_data(data)
        resp.status_code = parser.get_status_code()
        return resp

    async def close(self) -> None:
        for _, writer, _ in self._idle:
            writer.close()
        self._idle.clear()
