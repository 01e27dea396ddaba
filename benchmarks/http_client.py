"""A small HTTP/1.1 client on asyncio streams, for the load benchmark's simulated annotators.

Each annotator holds one keep-alive connection and sends one request at a time on it, as a browser tab does.
httpx, the benchmark's first client, spent several milliseconds of CPU a request in its connection pool and
request models; with 1,000 annotators the load generator, which shares the 2-core machine with the service and
its database, then took CPU the service needed (benchmarks/load_service.py prints the generator's own CPU per
label). This client does only what the benchmark needs: GET and POST with a JSON body, Content-Length or chunked
responses, and one resend on a fresh connection when a kept-alive connection turns out closed before any byte
of the answer came back (the service's idle timeout, app.cli.KEEP_ALIVE_S).
"""

from __future__ import annotations

import asyncio
import json as jsonlib


class HTTPError(Exception):
    """The request got no complete answer (connection refused or dropped, malformed answer, timeout)."""


class Response:
    __slots__ = ("status_code", "headers", "content")

    def __init__(self, status_code: int, headers: dict[str, str], content: bytes):
        self.status_code, self.headers, self.content = status_code, headers, content

    def json(self):
        return jsonlib.loads(self.content)


class Connection:
    """One keep-alive connection to host:port; requests are sent one after another, never interleaved."""

    def __init__(self, host: str, port: int, *, timeout: float = 60.0):
        self.host, self.port, self.timeout = host, port, timeout
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._host_line = f"Host: {host}:{port}\r\n".encode()

    async def get(self, path: str, headers: dict[str, str] | None = None) -> Response:
        return await self.request("GET", path, headers)

    async def post(self, path: str, headers: dict[str, str] | None = None, json=None) -> Response:
        return await self.request("POST", path, headers, json)

    async def request(self, method: str, path: str, headers: dict[str, str] | None = None, json=None) -> Response:
        body = b"" if json is None else jsonlib.dumps(json).encode()
        head = [f"{method} {path} HTTP/1.1\r\n".encode(), self._host_line]
        for k, v in (headers or {}).items():
            head.append(f"{k}: {v}\r\n".encode("latin-1"))
        if json is not None:
            head.append(b"Content-Type: application/json\r\n")
        if body or method == "POST":
            head.append(f"Content-Length: {len(body)}\r\n".encode())
        data = b"".join(head) + b"\r\n" + body
        try:
            return await asyncio.wait_for(self._exchange(data), self.timeout)
        except asyncio.TimeoutError as exc:
            await self.close()
            raise HTTPError(f"{method} {path}: no answer in {self.timeout:.0f} s") from exc

    async def _exchange(self, data: bytes) -> Response:
        for attempt in (0, 1):
            reused = self._writer is not None
            try:
                if not reused:
                    await self._open()
                self._writer.write(data)
                await self._writer.drain()
                line = await self._reader.readline()
            except OSError as exc:
                await self.close()
                if reused and attempt == 0:  # the server closed the idle connection: once more on a new one
                    continue
                raise HTTPError(f"{type(exc).__name__}: {exc}") from exc
            if not line:
                await self.close()
                if reused and attempt == 0:
                    continue
                raise HTTPError("the connection closed before an answer")
            try:
                return await self._read_answer(line)
            except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError) as exc:
                await self.close()
                raise HTTPError(f"{type(exc).__name__}: {exc}") from exc
        raise AssertionError("unreachable")

    async def _open(self) -> None:
        self._reader, self._writer = await asyncio.open_connection(self.host, self.port, limit=1 << 20)

    async def _read_answer(self, status_line: bytes) -> Response:
        parts = status_line.split(b" ", 2)
        if len(parts) < 2 or not parts[0].startswith(b"HTTP/1."):
            raise ValueError(f"not an HTTP/1.x status line: {status_line[:60]!r}")
        status = int(parts[1])
        raw = await self._reader.readuntil(b"\r\n\r\n")
        headers = {}
        for h in raw[:-4].split(b"\r\n"):
            if h:
                k, _, v = h.partition(b":")
                headers[k.strip().lower().decode("latin-1")] = v.strip().decode("latin-1")
        if headers.get("transfer-encoding", "").lower() == "chunked":
            chunks = []
            while True:
                size = int((await self._reader.readline()).split(b";", 1)[0], 16)
                if size == 0:
                    await self._reader.readuntil(b"\r\n")  # (no trailers from this service)
                    break
                chunks.append(await self._reader.readexactly(size))
                await self._reader.readexactly(2)
            content = b"".join(chunks)
        else:
            content = await self._reader.readexactly(int(headers.get("content-length", "0")))
        if headers.get("connection", "").lower() == "close":
            await self.close()
        return Response(status, headers, content)

    async def close(self) -> None:
        w, self._reader, self._writer = self._writer, None, None
        if w is not None:
            w.close()
            try:
                await w.wait_closed()
            except OSError:
                pass
