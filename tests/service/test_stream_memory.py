"""Memory of idle streams: what N started, then silent, streams add to a real worker process's resident memory."""

from __future__ import annotations

import asyncio
import json
import re

import httpx
import pytest
import websockets
from serve_helpers import start_server
from service_helpers import make_key

N_IDLE = 50
BOUND_MIB = 0.25
"""Per idle stream. Measured 0.06 MiB (a Refiner is ~11 KiB, the rest the WebSocket connection, its session and
its buffers); the service promises at most 1 MiB, and the bound sits well under that so that a regression shows."""


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


def open_streams(url: str) -> float:
    """The server's ``physiopose_open_streams`` gauge (``GET /metrics``): streams registered and not yet released."""
    text = httpx.get(url + "/metrics", timeout=10).text
    values = re.findall(r"^physiopose_open_streams(?:\{[^}]*\})? (\S+)$", text, re.MULTILINE)
    assert values, "no physiopose_open_streams in /metrics"
    return sum(map(float, values))


async def until_open_streams(url: str, n: int, guard_s: float = 60.0) -> None:
    """Wait until the server counts ``n`` open streams; ``guard_s`` only fails a test that would hang."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + guard_s
    while (got := await asyncio.to_thread(open_streams, url)) != n:
        assert loop.time() < deadline, f"the server counts {got:g} open streams, not {n}, after {guard_s:g} s"
        await asyncio.sleep(0.05)


def frame(rec, t: int) -> str:
    return json.dumps(
        {
            "type": "frame",
            "seq": t,
            "normalized": rec.normalized[t, :, :2].tolist(),
            "world": rec.world[t].tolist(),
            "visibility": rec.visibility[t].tolist(),
        }
    )


async def open_idle(url: str, key: str, rec, i: int, compression: str | None):
    """A stream that started and refined three frames, then goes silent (it stays open)."""
    ws = await websockets.connect(url, additional_headers={"Authorization": f"Bearer {key}"}, compression=compression)
    await ws.send(json.dumps({"type": "start", "fps": rec.fps, "participant_id": f"idle-{i}"}))
    assert json.loads(await ws.recv())["type"] == "started"
    for t in range(3):
        await ws.send(frame(rec, t))
        assert json.loads(await ws.recv())["type"] == "result"
    return ws


async def idle_growth(http_url: str, key: str, rec, pid: int, compression: str | None) -> float:
    """Resident memory growth of the worker per idle stream (bytes), after a first round that is closed again
    (the first streams' one-time allocations: imports on first use, pools, buffers). Each measurement is taken
    once the server has done with the streams what the test names: released all of the first round (their final
    stores written), registered all of the second."""
    url = http_url.replace("http", "ws") + "/v1/stream"
    first = [await open_idle(url, key, rec, i, compression) for i in range(5)]
    for ws in first:
        await ws.close()
    await until_open_streams(http_url, 0)
    before = rss_bytes(pid)
    conns = [await open_idle(url, key, rec, 100 + i, compression) for i in range(N_IDLE)]
    try:
        await until_open_streams(http_url, N_IDLE)
        return (rss_bytes(pid) - before) / N_IDLE
    finally:
        for ws in conns:
            await ws.close()


@pytest.mark.parametrize("compression", [None, "deflate"], ids=["plain", "permessage-deflate"])
def test_an_idle_stream_holds_well_under_a_mebibyte(tmp_path, svc_recording, compression):
    key = make_key(f"sqlite:///{tmp_path / 'service.sqlite3'}", "clinic")
    srv = start_server(tmp_path, 1, {"PHYSIOPOSE_MAX_STREAMS_PER_KEY": "200"})
    try:
        per_stream = asyncio.run(idle_growth(srv.url, key, svc_recording, srv.proc.pid, compression))
    finally:
        srv.stop()
    assert per_stream < BOUND_MIB * 2**20, f"{per_stream / 2**20:.3f} MiB per idle stream"
