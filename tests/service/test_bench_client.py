"""The load benchmark's own HTTP client (benchmarks/http_client.py), against a small asyncio server that answers
the ways a server may: Content-Length and chunked bodies, keep-alive, an idle connection closed under the client,
a connection dropped mid-answer."""

from __future__ import annotations

import asyncio
import json
import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.http_client import Connection, HTTPError  # noqa: E402


class Server:
    """Answers each request by its path; records the requests and the connections they came on."""

    def __init__(self):
        self.requests: list[tuple[int, str, str, dict, bytes]] = []  # (connection no., method, path, headers, body)
        self.connections = 0
        self.writers: list[asyncio.StreamWriter] = []

    async def handle(self, reader, writer):
        self.connections += 1
        conn = self.connections
        self.writers.append(writer)
        try:
            while True:
                line = await reader.readline()
                if not line:
                    return
                method, path, _ = line.decode().split(" ", 2)
                raw = await reader.readuntil(b"\r\n\r\n")
                headers = {k.lower(): v for k, _, v in
                           (h.partition(": ") for h in raw.decode()[:-4].split("\r\n") if h)}
                body = await reader.readexactly(int(headers.get("content-length", "0")))
                self.requests.append((conn, method, path, headers, body))
                if path == "/json":
                    out = json.dumps({"got": json.loads(body or b"null"), "conn": conn}).encode()
                    writer.write(b"HTTP/1.1 201 Created\r\nContent-Type: application/json\r\n"
                                 + f"Content-Length: {len(out)}\r\n\r\n".encode() + out)
                elif path == "/chunked":
                    writer.write(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n"
                                 b"5\r\nhello\r\n7;ext=1\r\n, world\r\n0\r\n\r\n")
                elif path == "/close":
                    writer.write(b"HTTP/1.1 404 Not Found\r\nContent-Length: 4\r\nConnection: close\r\n\r\nnope")
                    await writer.drain()
                    writer.close()
                    return
                elif path == "/cut":  # promises 100 bytes, sends 3, hangs up
                    writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 100\r\n\r\nabc")
                    await writer.drain()
                    writer.close()
                    return
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            return

    def drop_idle(self):
        """The server's keep-alive timeout: every open connection closed while no request is in flight."""
        for w in self.writers:
            w.close()
        self.writers.clear()


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


async def with_server(body):
    server = Server()
    srv = await asyncio.start_server(server.handle, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    try:
        return await body(server, port)
    finally:
        srv.close()


def test_bodies_keep_alive_and_headers():
    async def body(server, port):
        c = Connection("127.0.0.1", port)
        r1 = await c.post("/json", headers={"Authorization": "Bearer t1"}, json={"instruction": "open it"})
        r2 = await c.get("/chunked")
        r3 = await c.post("/json", json=None)
        await c.close()
        return server, r1, r2, r3

    server, r1, r2, r3 = run(with_server(body))
    assert r1.status_code == 201 and r1.json() == {"got": {"instruction": "open it"}, "conn": 1}
    assert r2.status_code == 200 and r2.content == b"hello, world"
    assert r3.json() == {"got": None, "conn": 1}  # the same connection all along
    assert server.connections == 1
    _, method, path, headers, sent = server.requests[0]
    assert (method, path) == ("POST", "/json") and headers["authorization"] == "Bearer t1"
    assert headers["content-type"] == "application/json" and json.loads(sent) == {"instruction": "open it"}
    assert server.requests[1][3].get("content-length") is None  # a GET sends no body
    assert server.requests[2][3]["content-length"] == "0"


def test_an_idle_connection_closed_by_the_server_is_reopened_once():
    async def body(server, port):
        c = Connection("127.0.0.1", port)
        first = await c.post("/json", json=1)
        server.drop_idle()
        await asyncio.sleep(0.05)
        second = await c.post("/json", json=2)
        await c.close()
        return server, first, second

    server, first, second = run(with_server(body))
    assert first.json()["conn"] == 1 and second.json() == {"got": 2, "conn": 2}
    assert [r[4] for r in server.requests] == [b"1", b"2"]  # sent once each: the closed one never got it


def test_connection_close_and_broken_answers():
    async def body(server, port):
        c = Connection("127.0.0.1", port)
        closed = await c.get("/close")
        after = await c.post("/json", json="x")  # a new connection, since the server said close
        with pytest.raises(HTTPError):
            await c.get("/cut")
        again = await c.post("/json", json="y")  # usable again afterwards
        await c.close()
        return server, closed, after, again

    server, closed, after, again = run(with_server(body))
    assert closed.status_code == 404 and closed.content == b"nope"
    assert after.json()["conn"] == 2 and again.json()["conn"] == 3  # /cut came on connection 2, which it ended
    assert [r[2] for r in server.requests].count("/cut") == 1  # once the answer began, a failure is not resent


def test_nothing_listening_is_an_http_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: refused

        async def body():
            with pytest.raises(HTTPError):
                await Connection("127.0.0.1", port).get("/")

        run(body())
