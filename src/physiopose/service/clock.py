"""The service's clock: what every timer of a worker reads, so that tests move time instead of waiting for it.

Each worker's :class:`~physiopose.service.context.ServiceContext` holds one :class:`Clock` (``ctx.clock``;
``create_app(clock=...)``), and these read it and nothing else:

* the stream's frame-rate limit (:class:`physiopose.service.streams.TokenBucket`, ``max_frame_rate``,
  ``rate_burst_s``);
* the stream's start and idle timeouts (``start_timeout_s``, ``idle_timeout_s``: :meth:`Clock.timeout` around each
  receive, physiopose.service.streams);
* the heartbeat's period (``stream_heartbeat_s``: :meth:`Clock.sleep`, physiopose.service.app);
* the failed-authentication window and the API-key cache (:class:`physiopose.service.auth.FailureLimiter`,
  :class:`physiopose.service.auth.Authenticator`), the fair share's decayed sums
  (:class:`physiopose.service.fairness.FairShare`) and each stream's pace
  (:class:`physiopose.service.fairness.Pace`, waited on with :meth:`Clock.sleep`), which take ``clock.monotonic``.

The contract (what a test double must keep):

* ``monotonic()`` — seconds from an arbitrary origin, never decreasing (every duration and deadline above);
* ``time()`` — seconds since the Unix epoch (wall time: timestamps stored or compared across processes);
* ``await sleep(s)`` — returns once ``monotonic()`` has advanced by at least ``s`` (``s <= 0``: yields to the event
  loop once);
* ``async with timeout(s) as cm`` — the block is cancelled once ``monotonic()`` has advanced by ``s`` and the
  ``async with`` then raises ``TimeoutError`` (asyncio's semantics); ``cm`` is an :class:`asyncio.Timeout`, so
  ``cm.reschedule(loop.time())`` ends the block at once (a revoked key, physiopose.service.streams).

:data:`SYSTEM_CLOCK` is the real one: :func:`time.monotonic`, :func:`time.time`, :func:`asyncio.sleep` and
:func:`asyncio.timeout` themselves (the event loop's time is ``time.monotonic``), so production pays nothing for
the indirection. The tests' double (``tests/service/fake_clock.py``) moves only when a test advances it.
"""

from __future__ import annotations

import asyncio
import time
from contextlib import AbstractAsyncContextManager
from typing import Protocol, runtime_checkable

__all__ = ["SYSTEM_CLOCK", "Clock", "SystemClock"]


@runtime_checkable
class Clock(Protocol):
    """What the service's timers read (contract in :mod:`physiopose.service.clock`)."""

    def monotonic(self) -> float:
        """Seconds from an arbitrary origin; never decreases."""
        ...

    def time(self) -> float:
        """Seconds since the Unix epoch."""
        ...

    async def sleep(self, seconds: float, /) -> None:
        """Return once :meth:`monotonic` has advanced by ``seconds``."""
        ...

    def timeout(self, seconds: float, /) -> AbstractAsyncContextManager[asyncio.Timeout]:
        """Cancel the block once :meth:`monotonic` has advanced by ``seconds`` (then ``TimeoutError``)."""
        ...


class SystemClock:
    """The real clock: the standard library's functions, unwrapped."""

    monotonic = staticmethod(time.monotonic)
    time = staticmethod(time.time)
    sleep = staticmethod(asyncio.sleep)
    timeout = staticmethod(asyncio.timeout)

    def __repr__(self) -> str:
        return "SystemClock()"


SYSTEM_CLOCK: Clock = SystemClock()
"""The clock of every service that is not given another."""
