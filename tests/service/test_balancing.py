"""Connections spread over the worker processes: ``physiopose serve --workers 2`` hands every new connection to the
worker with the fewest open connections (the supervisor accepts them: physiopose.service.handoff); with
``--balance reuseport`` each worker has a listening socket of its own (``SO_REUSEPORT``), and the kernel hands every
new connection to one of them by a hash."""

from __future__ import annotations

import asyncio
import errno
import json
import math
import pickle
import signal
import socket
import sys
import time
from collections import Counter

import pytest
import websockets
from serve_helpers import listening_sockets, start_server
from service_helpers import make_key

from physiopose.service.cli import ReusePortListener, balance_mode, reuseport_socket
from physiopose.service.db import Storage
from physiopose.service.handoff import Dispatcher, WorkerSlot, least_loaded, recv_fds
from physiopose.service.streams import WORKER_HEADER

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the balancing modes are Linux's")

N_STREAMS = 40
MIN_SHARE = 5
"""With a uniform hash, a worker's count of 40 connections is Binomial(40, 1/2): one worker gets 4 or fewer with
probability 2 * (1 + 40 + 780 + 9880 + 91390) / 2**40 = 1.9e-7, so the bound never fails by chance in practice."""


def test_the_bound_is_statistically_safe():
    p_low = 2 * sum(math.comb(N_STREAMS, k) for k in range(MIN_SHARE)) / 2**N_STREAMS
    assert p_low == pytest.approx(1.857e-7, rel=1e-3)


def parent_pid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as fh:
        return int(fh.read().rsplit(")", 1)[1].split()[1])


async def open_streams(url: str, key: str, n: int) -> list[int]:
    """Open ``n`` streams at once (each started, one frame-less result), keep all open, then end them; the worker
    pid of each from its handshake's response header."""
    conns = []
    try:
        for i in range(n):
            ws = await websockets.connect(
                url, additional_headers={"Authorization": f"Bearer {key}"}, compression=None, open_timeout=60
            )
            conns.append(ws)
            await ws.send(json.dumps({"type": "start", "fps": 30.0, "participant_id": f"p{i}"}))
        for ws in conns:
            assert json.loads(await ws.recv())["type"] == "started"
            await ws.send('{"type": "frame", "seq": 0}')
            result = json.loads(await ws.recv())
            assert result["type"] == "result" and result["detected"] is False
        return [int(ws.response.headers[WORKER_HEADER]) for ws in conns]
    finally:
        for ws in conns:
            await ws.close()


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("balance")
    key = make_key(f"sqlite:///{tmp / 'service.sqlite3'}", "clinic")
    srv = start_server(tmp, 2, {"PHYSIOPOSE_MAX_STREAMS_PER_KEY": "100"})
    srv.key = key
    try:
        yield srv
    finally:
        srv.stop()


def test_streams_are_handed_to_the_least_loaded_worker(two_workers):
    srv = two_workers
    assert listening_sockets(srv.port) == 1  # the supervisor's socket; the workers listen on none
    pids = asyncio.run(open_streams(srv.url.replace("http", "ws") + "/v1/stream", srv.key, N_STREAMS))
    counts = Counter(pids)
    assert all(parent_pid(pid) == srv.proc.pid for pid in counts)  # the supervisor's two worker processes
    assert sorted(counts.values()) == [N_STREAMS // 2, N_STREAMS // 2], counts  # exactly even, not a hash's split


def test_reuseport_streams_of_one_run_spread_over_both_workers(tmp_path):
    key = make_key(f"sqlite:///{tmp_path / 'service.sqlite3'}", "clinic")
    srv = start_server(tmp_path, 2, {"PHYSIOPOSE_MAX_STREAMS_PER_KEY": "100"}, args=("--balance", "reuseport"))
    try:
        assert listening_sockets(srv.port) == 2  # one SO_REUSEPORT socket per worker (a shared socket would be 1)
        pids = asyncio.run(open_streams(srv.url.replace("http", "ws") + "/v1/stream", key, N_STREAMS))
    finally:
        srv.stop()
    counts = Counter(pids)
    assert len(counts) == 2, counts
    assert min(counts.values()) >= MIN_SHARE, counts


def test_least_loaded_counts_connections_handed_over_but_not_reported():
    a, b = WorkerSlot(1, handed=3, received=3, open=3), WorkerSlot(2, handed=2, received=0, open=0)
    assert a.load == 3 and b.load == 2 and least_loaded([a, b]) is b
    b.handed += 1
    assert least_loaded([a, b]) is a  # a tie: the one handed fewer
    a.open = 1  # two of a's connections closed
    assert least_loaded([a, b]) is a


class FakeWorker:
    """A worker's end of the hand-off, driven by the test: registers, receives descriptors, reports."""

    def __init__(self, path: str, pid: int):
        self.channel = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.channel.connect(path)
        self.channel.sendall(pid.to_bytes(8, "little"))
        self.received: list[socket.socket] = []

    def report(self, open_now: int) -> None:
        self.channel.sendall(len(self.received).to_bytes(8, "little") + open_now.to_bytes(8, "little", signed=True))

    def close(self) -> None:
        for c in self.received:
            c.close()
        self.channel.close()


def test_the_dispatcher_hands_each_connection_to_the_least_loaded_worker(tmp_path):
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    d = Dispatcher(listener, str(tmp_path / "handoff.sock"), workers=2)
    d.start()
    w1 = FakeWorker(str(tmp_path / "handoff.sock"), 101)
    clients: list[socket.socket] = []
    try:
        assert listening_sockets(port) == 0  # one of the two workers registered: not listening yet
        w2 = FakeWorker(str(tmp_path / "handoff.sock"), 102)
        deadline = time.monotonic() + 30
        while listening_sockets(port) != 1:  # both registered: the supervisor listens
            assert time.monotonic() < deadline
            time.sleep(0.01)

        def connect_and_find(n: int = 1) -> list[FakeWorker]:
            """Open ``n`` connections one after the other; the worker each was handed to."""
            out = []
            for _ in range(n):
                c = socket.create_connection(("127.0.0.1", port))
                clients.append(c)
                c.sendall(b"x")
                got = None
                deadline = time.monotonic() + 30  # a bound for a broken dispatcher, not a speed requirement
                while got is None:
                    assert time.monotonic() < deadline, "the connection was handed to no worker"
                    for w in (w1, w2):
                        if w.channel.fileno() < 0:
                            continue
                        w.channel.setblocking(False)
                        fds = recv_fds(w.channel)
                        if fds:
                            w.received.extend(socket.socket(fileno=fd) for fd in fds)
                            got = w
                            break
                assert got.received[-1].recv(1) == b"x"  # the worker holds the client's own connection
                out.append(got)
            return out

        # nothing reported yet: connections alternate, counted as handed over and not received
        first = connect_and_find(4)
        assert Counter(w is w1 for w in first) == Counter({True: 2, False: 2})
        # w1 reports its 2 connections open, w2 that both of its closed: the next three all go to w2 ...
        w1.report(2)
        w2.report(0)
        deadline = time.monotonic() + 30
        while d.slots and sorted(s.open for s in d.slots.values()) != [0, 2]:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        nxt = connect_and_find(3)
        assert all(w is w2 for w in nxt[:2])  # loads 2/0 -> 2/1 -> 2/2, then either
        # a worker that goes away gets no more connections
        w2.close()
        deadline = time.monotonic() + 30
        while len(d.slots) != 1:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert all(w is w1 for w in connect_and_find(2))
    finally:
        for c in clients:
            c.close()
        w1.close()
        d.stop()
        listener.close()


async def stream_until_closed(url: str, key: str, rec, n_frames: int, on_sent) -> int:
    """Stream ``n_frames`` frames as participant "anna", call ``on_sent()``, and return the close code seen."""
    async with websockets.connect(url, additional_headers={"Authorization": f"Bearer {key}"}) as ws:
        await ws.send(json.dumps({"type": "start", "fps": rec.fps, "participant_id": "anna"}))
        assert json.loads(await ws.recv())["type"] == "started"
        for t in range(n_frames):
            frame = {
                "type": "frame",
                "seq": t,
                "normalized": rec.normalized[t, :, :2].tolist(),
                "world": rec.world[t].tolist(),
                "visibility": rec.visibility[t].tolist(),
            }
            await ws.send(json.dumps(frame))
            assert json.loads(await ws.recv())["type"] == "result"
        on_sent()
        with pytest.raises(websockets.ConnectionClosed) as closed:
            await asyncio.wait_for(ws.recv(), 60)
        return closed.value.rcvd.code if closed.value.rcvd is not None else -1


def test_sigterm_stops_the_workers_gracefully_and_stores_the_streams(tmp_path, svc_recording):
    db_url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    key = make_key(db_url, "clinic")
    srv = start_server(tmp_path, 2, {"PHYSIOPOSE_MAX_FRAME_RATE": "5000", "PHYSIOPOSE_STORE_EVERY": "1000"})
    try:
        url = srv.url.replace("http", "ws") + "/v1/stream"
        code = asyncio.run(
            stream_until_closed(url, key, svc_recording, 25, lambda: srv.proc.send_signal(signal.SIGTERM))
        )
        assert srv.proc.wait(60) == 0
    finally:
        srv.stop()
    assert code == 1012  # "service restart": the worker closed the stream as it shut down
    assert listening_sockets(srv.port) == 0
    storage = Storage(db_url)
    try:  # the 25 frames were stored when the stream closed (store_every 1000 never came)
        record = storage.get_participant(storage.get_or_create_tenant("clinic"), "anna")
    finally:
        storage.close()
    assert record is not None and record.frames_total == 25


def worker_pids(supervisor: int) -> set[int]:
    """The supervisor's uvicorn worker processes (not multiprocessing's resource tracker)."""
    pids = set()
    with open(f"/proc/{supervisor}/task/{supervisor}/children") as fh:
        for pid in fh.read().split():
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as cmd:
                    if b"spawn_main" in cmd.read():
                        pids.add(int(pid))
            except FileNotFoundError:
                continue
    return pids


def served_by(url: str, key: str) -> int:
    return asyncio.run(open_streams(url, key, 1))[0]


def test_sighup_replaces_each_worker_and_the_new_ones_take_the_connections(two_workers):
    srv = two_workers
    url = srv.url.replace("http", "ws") + "/v1/stream"
    old = worker_pids(srv.proc.pid)
    assert len(old) == 2
    srv.proc.send_signal(signal.SIGHUP)  # uvicorn's rolling restart: a new worker ready before an old one stops
    deadline = time.monotonic() + 300
    while not (len(new := worker_pids(srv.proc.pid)) == 2 and not new & old and listening_sockets(srv.port) == 1):
        assert time.monotonic() < deadline, "the workers were not replaced"
        time.sleep(0.2)
    assert served_by(url, srv.key) in new


def test_the_shared_socket_of_uvicorn_is_still_there(tmp_path):
    key = make_key(f"sqlite:///{tmp_path / 'service.sqlite3'}", "clinic")
    srv = start_server(tmp_path, 2, args=("--balance", "shared"))
    try:
        assert listening_sockets(srv.port) == 1  # one socket, shared by both workers
        assert served_by(srv.url.replace("http", "ws") + "/v1/stream", key) in worker_pids(srv.proc.pid)
    finally:
        srv.stop()


def test_a_reuseport_listener_becomes_a_socket_of_its_own_in_each_process():
    listener = ReusePortListener("127.0.0.1", 0)
    try:
        assert listener.port > 0  # port 0 became a real port in the supervisor
        # what a worker gets when it unpickles its arguments: a new socket on the same port, made by standard-library
        # calls only (a worker must not import physiopose before it answers uvicorn's first health check)
        assert b"physiopose" not in pickle.dumps(listener)
        a = pickle.loads(pickle.dumps(listener))
        b = pickle.loads(pickle.dumps(listener))
        try:
            assert isinstance(a, socket.socket) and a.fileno() != b.fileno()
            assert a.getsockname() == b.getsockname() == ("127.0.0.1", listener.port)
            assert a.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT) == 1
            a.listen()
            b.listen()
            assert listening_sockets(listener.port) == 2
        finally:
            a.close()
            b.close()
        # a socket without SO_REUSEPORT cannot take the port
        plain = socket.socket()
        try:
            with pytest.raises(OSError) as exc:
                plain.bind(("127.0.0.1", listener.port))
            assert exc.value.errno == errno.EADDRINUSE
        finally:
            plain.close()
    finally:
        listener.close()


def test_a_port_in_use_fails_before_any_worker_starts():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError) as exc:
            reuseport_socket("127.0.0.1", taken.getsockname()[1])
        assert exc.value.errno == errno.EADDRINUSE


def test_balance_modes():
    assert balance_mode("auto") == "least-loaded"
    assert balance_mode("least-loaded") == "least-loaded"
    assert balance_mode("shared") == "shared"
    assert balance_mode("reuseport") == "reuseport"
    import typer

    with pytest.raises(typer.Exit):
        balance_mode("round-robin")
