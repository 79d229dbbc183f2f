"""Issue 22: the service under a hostile tenant (and a hostile stranger).

One test (or a group) per finding, each failing on the service as it was before the fixes: unbounded request
headers, a quadratic column check, 500/1011 on valid-looking numbers, the racy failed-authentication limit, and the
clean-ups (a deleted tenant's stores, upload spools after a crash). Real servers: a ``physiopose serve`` subprocess
for memory, in-process uvicorn servers where a test needs a setting small.
"""

from __future__ import annotations

import json
import socket
import threading

import httpx
import pytest
from service_helpers import ServerProcess, make_key
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

MiB = 1024 * 1024


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def recv(ws) -> dict:
    return json.loads(ws.recv(timeout=30))


def expect_close(ws) -> tuple[int, str, list]:
    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=30)))
    except ConnectionClosed as exc:
        assert exc.rcvd is not None, "no close frame from the server"
        return exc.rcvd.code, exc.rcvd.reason, messages


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory):
    """``physiopose serve`` (one worker = one process) with two tenants' keys, logging at info level."""
    tmp = tmp_path_factory.mktemp("hostile")
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b")}
    srv = ServerProcess(
        db_url,
        env={
            "PHYSIOPOSE_MAX_FRAME_RATE": "5000",
            "PHYSIOPOSE_HEADER_TIMEOUT_S": "5",
            "PHYSIOPOSE_AUTH_FAILURES_PER_MINUTE": "1000",
        },
        log_path=tmp / "server.log",
        log_level="info",
    ).start()
    srv.keys = keys
    srv.tmp = tmp
    try:
        yield srv
    finally:
        srv.stop()


# --- 1. request heads are bounded ------------------------------------------------------------------------------
def _send_endless_headers(port: int, megabytes: int, answers: list) -> None:
    """``GET /healthz`` and then ``megabytes`` MiB of 8,000-byte header lines, never ending the headers; appends
    what the server answered (b"" if it just closed)."""
    s = socket.create_connection(("127.0.0.1", port))
    try:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        line = b"X-Filler: " + b"a" * 7988 + b"\r\n"
        try:
            for _ in range(megabytes * MiB // len(line)):
                s.sendall(line)
        except OSError:  # the server refused and closed: its answer is already in our receive buffer
            pass
        s.settimeout(30)
        try:
            answers.append(s.recv(4096))
        except OSError:
            answers.append(b"")
    finally:
        s.close()


def test_endless_request_headers_get_431_in_bounded_memory(hostile_server):
    """Before: 16 connections each sending 8,000 header lines of 8,000 bytes were all buffered (1 GiB in 3.6 s,
    server RSS 940 -> 1,972 MiB); no answer until the header deadline closed them."""
    before = hostile_server.peak_rss()
    answers: list[bytes] = []
    threads = [
        threading.Thread(target=_send_endless_headers, args=(hostile_server.port, 4, answers)) for _ in range(16)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(answers) == 16
    for answer in answers:
        assert answer.startswith(b"HTTP/1.1 431 "), answer[:200]
        head, _, body = answer.partition(b"\r\n\r\n")
        assert b"x-content-type-options: nosniff" in head
        assert json.loads(body) == {"detail": "request headers exceed 32768 bytes"}
    grown = hostile_server.peak_rss() - before
    assert grown < 48 * MiB, f"the server's peak RSS grew by {grown / MiB:.0f} MiB for 64 MiB of headers"
    assert httpx.get(hostile_server.url + "/healthz").status_code == 200


def test_ordinary_requests_and_bodies_pass_the_header_bound(hostile_server):
    """The bound counts the head only: a body larger than it, arriving with the head, is not refused for it."""
    key = hostile_server.keys["A"]
    r = httpx.put(
        hostile_server.url + "/v1/participants/p01",
        content=json.dumps({"bone_ratios": {"ratios": {}, "std": {}}, "pad": "x" * 100_000}),
        headers={**bearer(key), "Content-Type": "application/json", "X-Long": "v" * 20_000},
    )
    assert r.status_code == 422 and "extra" in r.json()["detail"].lower(), r.text
    with httpx.Client() as c:  # a kept-alive connection: every request's head is counted from zero
        for _ in range(5):
            assert c.get(hostile_server.url + "/healthz", headers={"X-Long": "v" * 20_000}).status_code == 200
