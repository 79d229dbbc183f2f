"""Least-loaded hand-off of new connections between the worker processes (``physiopose serve --balance least-loaded``,
the default on Linux).

With one ``SO_REUSEPORT`` socket per worker the kernel spreads connections by a hash of their addresses: evenly on
average, but 36/24 or 52/48 in single runs, and the worst load runs were one worker's backlog (issue 23). Here the
supervisor process alone listens; a thread of its own (:class:`Dispatcher`) accepts every connection and passes
its file descriptor (``SCM_RIGHTS`` over a Unix socket) to the worker with the fewest open connections. A worker's
load is what it reports (its open connections, counted by uvicorn) plus the connections handed to it that it has
not reported receiving yet, so a burst of connections alternates between the workers before any report arrives.

The worker side is :class:`HandoffServer`, uvicorn's server with its start-up extended: it connects to the
supervisor, registers its pid, and turns every descriptor it receives into a connection of its own event loop
(``loop.connect_accepted_socket``, with uvicorn's protocol: limits, timeouts and graceful shutdown as usual). It
reports its open connections whenever it receives one and every 50 ms while they change. The supervisor listens
only once every worker has registered (or 30 s after the first did): a connection never waits for a worker that is
still warming up, and a listening port means a ready server, as with ``SO_REUSEPORT``.

Nothing here imports physiopose's engine: a worker unpickles :class:`HandoffProcess` before it answers uvicorn's
first health check.
"""

from __future__ import annotations

import array
import asyncio
import logging
import os
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from uvicorn.server import Server
from uvicorn.supervisors import multiprocess

log = logging.getLogger("uvicorn.error")

_REPORT = struct.Struct("<qq")  # worker -> supervisor: (connections received so far, connections open now)
_REGISTER = struct.Struct("<q")  # worker -> supervisor, first message: its pid
REPORT_INTERVAL_S = 0.05
"""How often a worker reports its open connections while they change (closes are noticed this late at most)."""
ALL_WORKERS_WAIT_S = 30.0
"""The supervisor starts listening when every worker has registered, or this long after the first one did."""


@dataclass
class WorkerSlot:
    """The supervisor's view of one worker: what it reported, and what was handed to it."""

    pid: int
    handed: int = 0
    received: int = 0
    open: int = 0

    @property
    def load(self) -> int:
        """Open connections, counting those handed over and not reported received yet."""
        return self.open + max(0, self.handed - self.received)


def least_loaded(slots: Sequence[WorkerSlot]) -> WorkerSlot:
    """The worker to hand the next connection to: the fewest open connections, then the fewest handed so far."""
    return min(slots, key=lambda s: (s.load, s.handed))


def send_fd(channel: socket.socket, fd: int) -> None:
    channel.sendmsg([b"c"], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", [fd]))])


def recv_fds(channel: socket.socket) -> list[int] | None:
    """The descriptors of one message from the supervisor ([] if none waits; None: the supervisor is gone)."""
    try:
        msg, ancdata, _flags, _addr = channel.recvmsg(16, socket.CMSG_SPACE(4 * 16))
    except (BlockingIOError, InterruptedError):
        return []
    except OSError:
        return None
    if not msg:
        return None
    fds: list[int] = []
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
            a = array.array("i")
            a.frombytes(data[: len(data) - len(data) % a.itemsize])
            fds.extend(a)
    return fds


class Dispatcher(threading.Thread):
    """The supervisor's thread: accepts the workers' registrations and every client connection, and hands each
    connection to the least-loaded registered worker."""

    def __init__(self, listener: socket.socket, registry_path: str, workers: int, backlog: int = 2048):
        super().__init__(name="physiopose-handoff", daemon=True)
        self.listener = listener
        self.backlog = backlog
        self.expected = workers
        self.registry = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.registry.bind(registry_path)
        self.registry.listen(64)
        self.registry_path = registry_path
        self.slots: dict[socket.socket, WorkerSlot] = {}
        self.listening = False
        self._first_registered: float | None = None
        self._stop_r, self._stop_w = socket.socketpair()
        self._sel = selectors.DefaultSelector()

    # --- life cycle -----------------------------------------------------------------------------------------------
    def stop(self) -> None:
        try:
            self._stop_w.send(b"x")
        except OSError:
            pass
        self.join(5)
        for s in (*self.slots, self.registry, self._stop_r, self._stop_w):
            s.close()
        try:
            os.unlink(self.registry_path)
        except FileNotFoundError:
            pass

    def run(self) -> None:
        self.listener.setblocking(False)
        self.registry.setblocking(False)
        self._sel.register(self.registry, selectors.EVENT_READ, self._on_register)
        self._sel.register(self._stop_r, selectors.EVENT_READ, None)
        while True:
            timeout = None if self.listening or self._first_registered is None else 0.5
            for key, _ in self._sel.select(timeout):
                if key.data is None:
                    return
                key.data(key.fileobj)
            self._maybe_listen()

    def _maybe_listen(self) -> None:
        if self.listening or self._first_registered is None:
            return
        if len(self.slots) >= self.expected or time.monotonic() - self._first_registered > ALL_WORKERS_WAIT_S:
            self.listener.listen(self.backlog)
            self._sel.register(self.listener, selectors.EVENT_READ, self._on_connection)
            self.listening = True

    # --- workers --------------------------------------------------------------------------------------------------
    def _on_register(self, registry: Any) -> None:
        try:
            channel, _ = registry.accept()
        except (BlockingIOError, InterruptedError):
            return
        channel.setblocking(False)
        self._sel.register(channel, selectors.EVENT_READ, self._on_first_message)

    def _on_first_message(self, channel: Any) -> None:
        try:
            data = channel.recv(64)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        self._sel.unregister(channel)
        if len(data) != _REGISTER.size:
            channel.close()
            return
        (pid,) = _REGISTER.unpack(data)
        self.slots[channel] = WorkerSlot(pid)
        self._sel.register(channel, selectors.EVENT_READ, self._on_report)
        if self._first_registered is None:
            self._first_registered = time.monotonic()
        log.info("worker %d takes connections handed over by the supervisor", pid)

    def _on_report(self, channel: Any) -> None:
        slot = self.slots.get(channel)
        while slot is not None:
            try:
                data = channel.recv(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""
            if len(data) != _REPORT.size:  # the worker is gone (or broke the protocol): no more connections to it
                self._drop(channel)
                return
            slot.received, slot.open = _REPORT.unpack(data)

    def _drop(self, channel: socket.socket) -> None:
        slot = self.slots.pop(channel, None)
        self._sel.unregister(channel)
        channel.close()
        if slot is not None:
            log.info("worker %d no longer takes connections", slot.pid)

    # --- clients --------------------------------------------------------------------------------------------------
    def _on_connection(self, listener: Any) -> None:
        while self.slots:
            try:
                conn, _ = listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. EMFILE: leave it in the backlog, try again at the next wake-up
                log.exception("accepting a connection failed")
                return
            try:
                self._hand_over(conn)
            finally:
                conn.close()  # the worker has its own descriptor now (or the connection is refused)

    def _hand_over(self, conn: socket.socket) -> None:
        tried: set[int] = set()
        while True:
            candidates = [s for s in self.slots.values() if id(s) not in tried]
            if not candidates:
                log.error("no worker could take a connection: closed")
                return
            slot = least_loaded(candidates)
            channel = next(c for c, s in self.slots.items() if s is slot)
            try:
                send_fd(channel, conn.fileno())
            except (BlockingIOError, InterruptedError):  # that worker's queue is full: the next one
                tried.add(id(slot))
                continue
            except OSError:
                self._drop(channel)
                continue
            slot.handed += 1
            return


class HandoffEndpoint:
    """What the supervisor gives each worker instead of a listening socket: where to register (pickles as a path)."""

    def __init__(self, path: str):
        self.path = path

    def close(self) -> None:  # uvicorn closes its sockets on shutdown
        pass


class HandoffServer(Server):
    """uvicorn's server, taking its connections from the supervisor (:class:`Dispatcher`) instead of a socket."""

    _channel: socket.socket | None = None
    _received = 0
    _reported: tuple[int, int] | None = None
    _reporter: asyncio.TimerHandle | None = None

    async def startup(self, sockets: list[Any] | None = None) -> None:
        endpoints = [s for s in sockets or [] if isinstance(s, HandoffEndpoint)]
        await super().startup(sockets=[s for s in sockets or [] if not isinstance(s, HandoffEndpoint)])
        if self.should_exit or not endpoints:
            return
        config = self.config

        def create_protocol(_loop: asyncio.AbstractEventLoop | None = None) -> asyncio.Protocol:
            return config.http_protocol_class(  # type: ignore[call-arg]
                config=config, server_state=self.server_state, app_state=self.lifespan.state, _loop=_loop
            )

        loop = asyncio.get_running_loop()
        channel = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        channel.connect(endpoints[0].path)
        channel.sendall(_REGISTER.pack(os.getpid()))
        channel.setblocking(False)
        self._channel = channel
        loop.add_reader(channel.fileno(), self._on_channel, loop, create_protocol)
        self._report()

    def _on_channel(self, loop: asyncio.AbstractEventLoop, create_protocol: Callable[..., asyncio.Protocol]) -> None:
        assert self._channel is not None
        while True:
            fds = recv_fds(self._channel)
            if fds is None:  # the supervisor is gone: its workers will be stopped too
                self._close_channel()
                return
            if not fds:
                break
            for fd in fds:
                self._received += 1
                sock = socket.socket(fileno=fd)
                task = loop.create_task(self._accept(loop, create_protocol, sock))
                self.server_state.tasks.add(task)
                task.add_done_callback(self.server_state.tasks.discard)
        self._report()

    async def _accept(
        self, loop: asyncio.AbstractEventLoop, create_protocol: Callable[..., asyncio.Protocol], sock: socket.socket
    ) -> None:
        try:
            await loop.connect_accepted_socket(create_protocol, sock)
        except OSError:  # the client went away while the connection was handed over
            sock.close()

    def _report(self) -> None:
        """Tell the supervisor (received, open) if it changed; again in 50 ms while connections are open."""
        if self._reporter is not None:
            self._reporter.cancel()
        self._reporter = None
        channel = self._channel
        if channel is None:
            return
        state = (self._received, len(self.server_state.connections))
        if state != self._reported:
            try:
                channel.send(_REPORT.pack(*state))
                self._reported = state
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._close_channel()
                return
        if state[1] or state != self._reported:
            self._reporter = asyncio.get_running_loop().call_later(REPORT_INTERVAL_S, self._report)

    def _close_channel(self) -> None:
        channel, self._channel = self._channel, None
        if self._reporter is not None:
            self._reporter.cancel()
            self._reporter = None
        if channel is not None:
            try:
                asyncio.get_running_loop().remove_reader(channel.fileno())
            except (RuntimeError, ValueError):
                pass
            channel.close()

    async def shutdown(self, sockets: list[Any] | None = None) -> None:
        self._close_channel()  # first: the supervisor hands this worker no more connections
        await super().shutdown(sockets=[s for s in sockets or [] if not isinstance(s, HandoffEndpoint)])


class HandoffProcess(multiprocess.Process):
    """uvicorn's worker process, running a :class:`HandoffServer`."""

    @property
    def server(self) -> Server:
        if self._server is None:
            self._server = HandoffServer(config=self.config)
        return self._server


def run_supervisor(config: Any, listener: socket.socket, registry_dir: str) -> None:
    """uvicorn's multi-worker supervisor with its workers fed by a :class:`Dispatcher` on ``listener`` (bound, not
    listening: the dispatcher listens once the workers are ready)."""
    path = os.path.join(registry_dir, "handoff.sock")
    dispatcher = Dispatcher(listener, path, config.workers, backlog=config.backlog)
    dispatcher.start()
    original = multiprocess.Process
    multiprocess.Process = HandoffProcess  # type: ignore[misc]  # every worker uvicorn starts (also on restarts)
    try:
        multiprocess.Multiprocess(config, sockets=[HandoffEndpoint(path)]).run()  # type: ignore[list-item]
    finally:
        multiprocess.Process = original  # type: ignore[misc]
        dispatcher.stop()
        listener.close()
