"""A clock that moves only when a test says so (:class:`FakeClock`), and a wait on a condition (:func:`wait_for`).

:class:`FakeClock` keeps the contract of :class:`physiopose.service.clock.Clock`: give it to ``create_app(clock=...)``
(or to a ``ServiceContext``) and the service's frame-rate limit, timeouts, heartbeat, failed-authentication window,
key cache and fair share all read it. Its sleeps and timeouts end when :meth:`FakeClock.advance` reaches their
deadline, never before, in whichever thread's event loop they run (a ``ThreadServer``'s): the test thread
advances, the server's loop is woken through ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(order=True)
class _Waiter:
    deadline: float
    seq: int
    kind: str = field(compare=False)  # "sleep" or "timeout"
    loop: asyncio.AbstractEventLoop = field(compare=False)
    fire: Callable[[], None] = field(compare=False)  # run in ``loop``'s thread


class FakeClock:
    """``monotonic()`` starts at ``start`` and ``time()`` at ``epoch``; both move only by :meth:`advance`."""

    def __init__(self, start: float = 1000.0, epoch: float = 1_767_225_600.0):
        self._now = start
        self._wall_offset = epoch - start
        self._waiters: list[_Waiter] = []
        self._seq = 0
        self._lock = threading.Lock()

    # --- the Clock protocol ---------------------------------------------------------------------------------
    def monotonic(self) -> float:
        with self._lock:
            return self._now

    def time(self) -> float:
        with self._lock:
            return self._now + self._wall_offset

    async def sleep(self, seconds: float, /) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        loop = asyncio.get_running_loop()
        done = loop.create_future()
        waiter = self._add(seconds, "sleep", loop, lambda: done.done() or done.set_result(None))
        try:
            await done
        finally:
            self._remove(waiter)

    def timeout(self, seconds: float, /) -> _FakeTimeout:
        return _FakeTimeout(self, seconds)

    # --- the test's side ------------------------------------------------------------------------------------
    def advance(self, seconds: float) -> None:
        """Move time on by ``seconds`` (>= 0) and end the sleeps and timeouts due by then (in deadline order)."""
        if not seconds >= 0:
            raise ValueError(f"a clock does not go back (advance({seconds!r}))")
        with self._lock:
            self._now += seconds
            due = sorted(w for w in self._waiters if w.deadline <= self._now)
            self._waiters = [w for w in self._waiters if w.deadline > self._now]
        for w in due:
            try:
                w.loop.call_soon_threadsafe(w.fire)
            except RuntimeError:  # that loop is closed: nobody is waiting any more
                pass

    def pending(self, kind: str | None = None) -> list[float]:
        """Deadlines (sorted) of the sleeps and timeouts not yet due (``kind``: ``"sleep"`` or ``"timeout"`` only)."""
        with self._lock:
            return sorted(w.deadline for w in self._waiters if kind is None or w.kind == kind)

    # --- internals --------------------------------------------------------------------------------------------
    def _add(self, seconds: float, kind: str, loop: asyncio.AbstractEventLoop, fire: Callable[[], None]) -> _Waiter:
        with self._lock:
            self._seq += 1
            w = _Waiter(self._now + seconds, self._seq, kind, loop, fire)
            self._waiters.append(w)
            return w

    def _remove(self, waiter: _Waiter) -> None:
        with self._lock:
            if waiter in self._waiters:
                self._waiters.remove(waiter)


class _FakeTimeout:
    """``async with clock.timeout(s) as cm``: an :class:`asyncio.Timeout` with no deadline of its own, expired (by
    ``cm.reschedule(loop.time())``, asyncio's own way) when the fake clock reaches ``s`` after the entry."""

    def __init__(self, clock: FakeClock, seconds: float):
        self._clock = clock
        self._seconds = seconds
        self._inner: asyncio.Timeout | None = None
        self._waiter: _Waiter | None = None

    async def __aenter__(self) -> asyncio.Timeout:
        loop = asyncio.get_running_loop()
        inner = asyncio.timeout(None)
        cm = await inner.__aenter__()
        self._inner = inner

        def expire() -> None:
            try:
                cm.reschedule(loop.time())
            except RuntimeError:  # already left, or already expiring
                pass

        if self._seconds <= 0:
            expire()
        else:
            self._waiter = self._clock._add(self._seconds, "timeout", loop, expire)
        return cm

    async def __aexit__(self, *exc: Any) -> bool | None:
        if self._waiter is not None:
            self._clock._remove(self._waiter)
        assert self._inner is not None
        return await self._inner.__aexit__(*exc)


def wait_for(condition: Callable[[], Any], timeout: float = 60.0, what: str = "the condition", poll: float = 0.01):
    """Poll ``condition()`` until it is true and return its value; ``timeout`` (real seconds) only guards against a
    test that would otherwise hang: reaching it is a failure, never a step of the test."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} did not happen within {timeout:g} s")
        time.sleep(poll)
