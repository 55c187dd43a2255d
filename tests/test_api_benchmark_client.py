"""The open loop's load generator (``api_benchmark._Connections``) against a real socket server."""

from __future__ import annotations

import asyncio
import json

from mentalsim.app.benchmarks.api import _Connections


async def _serve(close_after: int, seen: list):
    """An HTTP/1.1 server that answers each POST with its JSON body's ``n`` and closes a
    connection after ``close_after`` answers, as a server closes idle keep-alive ones."""

    async def handle(reader, writer):
        for _ in range(close_after):
            head = await reader.readuntil(b"\r\n\r\n")
            length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
            seen.append(json.loads(await reader.readexactly(length))["n"])
            body = b'{"ok": true}'
            writer.write(
                b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\n"
                b"Content-Length: %d\r\n\r\n%s" % (len(body), body)
            )
            await writer.drain()
        writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0)


def test_a_keep_alive_connection_the_server_closed_is_retried_on_a_new_one():
    async def run():
        seen: list[int] = []
        server = await _serve(close_after=2, seen=seen)
        port = server.sockets[0].getsockname()[1]
        connections = _Connections(f"http://127.0.0.1:{port}")
        statuses = []
        for n in range(6):  # one at a time: each reuses the connection of the one before
            statuses.append(await connections.post("/v1/sequence", json.dumps({"n": n}).encode()))
            await asyncio.sleep(0.01)  # the server has closed it after every second answer
        concurrent = await asyncio.gather(
            *(connections.post("/x", json.dumps({"n": n}).encode()) for n in range(6, 16))
        )
        connections.close()
        server.close()
        await server.wait_closed()
        return statuses + list(concurrent), seen

    statuses, seen = asyncio.run(run())
    assert statuses == [200] * 16
    assert sorted(seen) == list(range(16))  # each request reached the server exactly once


def test_a_server_that_is_not_there_counts_as_a_failed_request():
    async def run():
        server = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        server.close()
        await server.wait_closed()
        return await _Connections(f"http://127.0.0.1:{port}").post("/x", b"{}")

    assert asyncio.run(run()) == 0
