"""Fair shares of a worker between tenants: each stream's pace, the tenants' turns, admission of new streams.

One worker process refines the frames of all its streams on one event loop. A tenant that floods (issue 22: 30
streams sending as fast as they can) made every other tenant's frames wait behind its own: their p99 went from
7 ms to 2.3-4.5 s, and their frames were refused as ``rate_limited`` when they finally arrived together. What is
shared is the worker's event loop, so that is what is divided, by *demand*, which only the WebSocket sessions
(physiopose.service.streams) see: a stream sending faster than it declared, and the messages the streams have
read and wait to be handled. (An earlier version divided a CPU budget by the CPU each tenant had used: it never
engaged on a host that gave the worker less than its core, and on a saturated worker every stream gets about the
same CPU, so usage did not tell the flooder from its victims.) The rules apply on a worker *shared* by streams of
at least two tenants; a worker whose streams are all one tenant's has nobody to be fair to, and neither applies:

* **A stream's pace** (:class:`Pace`). A stream declared its frame rate (``fps`` in its start message). It may
  read frames at that rate plus :data:`PACE_HEADROOM`, and catch up at once, after its frames were held up, with
  what it saved by sending below that pace, up to ``rate_burst_s`` of it; a stream that sends faster reads its
  next message only when its pace allows it. The excess *waits unread*: it stays in the connection, whose queue
  stops reading the socket, so it costs the worker nothing (no receive, no parse, no reply) and the sender's own
  writes block. Its frames come back late and none is dropped (so the protocol has no new answer); its own
  streams only. Frames count, not messages (a binary batch of 8 frames spends 8). A stream its pace held back
  in the last :data:`AHEAD_S` is *ahead of its rate*.
* **The tenants' turns** (:meth:`FairShare.turn`). Every message a stream has read waits for its turn, and the
  turns go, one per turn of the event loop, to the waiting stream of the tenant that has had the least of the
  worker's time for its weight (start-time fair queueing: each turn's CPU time, divided by the tenant's
  :meth:`FairShare.weight`, is added to its *virtual time*; a tenant that starts waiting again starts from the
  virtual time of the turn last given, so time it left unused is not saved up; a tenant's own streams take their
  turns in the order they asked). A tenant's weight is its open streams on the worker less those *ahead of their
  rate* (a stream its pace held back in the last :data:`AHEAD_S`: its client sends faster than it declared), at
  least one. So a tenant that uses less than its part is served first and its frames do not queue behind
  another's backlog; what it leaves goes to the tenants that want more (the worker is never idle while a stream
  waits); tenants that all want more get parts in proportion to their streams that send within their rates:
  sending faster than declared buys nothing, and streams that do count for nothing. One turn per turn of the loop
  also means that a stream with a backlog no longer keeps the loop for all of it, and that the loop reads the
  sockets between two turns.

**Admission** (:meth:`FairShare.admit`): a new stream is refused (close 1013 ``server_busy``, retry later) while
the worker is *full*, so that it does not degrade the streams already open: while the turns of the last second or
so (time constant :data:`TAU_S`) waited :data:`FULL_WAIT_S` on average (the worker does not keep up with what its
streams send within their paces, whatever the reason: a flood, a host that gives the worker less than a core), or
while its event-loop thread's CPU is at ``worker_busy_share`` of a core.

Not done, measured (docs/SERVICE.md, "Issue 22's attacks"): when what the streams send within their paces is
more than a worker does (30 legitimate streams and 15 flooding ones per worker on the 2-core host while other jobs
took most of a core; on the idle host the same kept the legitimate p99 at 8.5 ms), the
flood's streams are not held back by their pace, so they count in their tenant's weight, and the legitimate
frames wait for seconds; and admission counts turn waits only on a shared worker, so a flood that connects to
workers of one tenant is admitted. Refusing it would take admission on every worker by the streams' backlog (a
stream whose next message was already waiting when it asked for it).

``worker_busy_share`` is the knob: the CPU budget of admission, and 0 turns all of this off. Everything here runs
on the worker's event loop (no locks); ``clock`` is a monotonic clock (seconds), injectable: the service gives
``ServiceContext.clock.monotonic`` (physiopose.service.clock), and the streams wait :meth:`Pace.wait_s` on that
clock's ``sleep``. The turns' order is the event loop's, not the clock's.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

TAU_S = 1.0
"""Time constant of the decayed sums (seconds): the CPU usage and the turns' waits react within about a second."""

PACE_HEADROOM = 0.25
"""A stream's pace is its declared frame rate plus this fraction: a stream whose frames were held up for longer
than its burst catches up at a quarter of its rate."""

AHEAD_S = 1.0
"""A stream its pace held back this recently sends faster than it declared (seconds): it adds nothing to its
tenant's share of the turns."""

FULL_WAIT_S = 0.05
"""The worker is full (admission) while the turns of the last second waited this long on average (seconds)."""

_EPS = 1e-6  # tokens: rounding of the clock's sums, not a frame


@dataclass
class _Decayed:
    """A sum that decays with time constant :data:`TAU_S`."""

    value: float = 0.0
    at: float = 0.0

    def decayed(self, now: float) -> float:
        return self.value * math.exp(-(now - self.at) / TAU_S) if now > self.at else self.value

    def add(self, now: float, amount: float) -> None:
        self.value = self.decayed(now) + amount
        self.at = now


class Pace:
    """A stream's own share: the frame rate it declared, plus :data:`PACE_HEADROOM`.

    A token bucket that may go into debt: ``rate = fps * (1 + PACE_HEADROOM)`` tokens per second accrue up to
    ``burst = max(1, rate * burst_s)``, starting at zero (a new stream has nothing to catch up with, and a flood
    gets no burst at its start); each message read spends its frames (at least one); the stream may read its next
    message while the tokens are not negative, else after :meth:`wait_s`. So in any time ``t`` a stream reads at
    most ``burst + 1 + rate * t`` frames; one that sends within its declared rate never waits; one whose frames
    were held up (its network, a stall of the server) reads them at once within the tokens it saved meanwhile.
    A stream its pace held back in the last :data:`AHEAD_S` is *ahead* of its rate (:meth:`ahead`): its client
    sends faster than it declared.
    """

    __slots__ = ("_clock", "at", "burst", "held", "rate", "tokens")

    def __init__(self, fps: float, burst_s: float, clock: Callable[[], float] = time.monotonic):
        self.rate = fps * (1.0 + PACE_HEADROOM)
        self.burst = max(1.0, self.rate * burst_s)
        self.tokens = 0.0
        self._clock = clock
        self.at = clock()
        self.held = -math.inf  # when the pace last held the stream back

    def _refill(self) -> float:
        now = self._clock()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        return now

    def spend(self, frames: int) -> None:
        """A message of ``frames`` frames (a message without frames counts as one) was read."""
        self._refill()
        self.tokens -= max(1, frames)

    def wait_s(self) -> float:
        """Seconds until the stream may read its next message (0: now; otherwise the pace holds it back)."""
        now = self._refill()
        if self.tokens >= -_EPS:
            return 0.0
        self.held = now
        return -self.tokens / self.rate

    def ahead(self) -> bool:
        """Did the pace hold the stream back in the last :data:`AHEAD_S`?"""
        return self._clock() - self.held < AHEAD_S


_Waiting = deque[tuple[asyncio.Future[None], float]]  # a tenant's streams waiting for a turn: (turn, asked at)


class FairShare:
    """Per worker: the tenants' open streams and their turns, the worker's CPU, admission of new streams."""

    def __init__(self, busy_share: float, clock: Callable[[], float] = time.monotonic):
        self.busy_share = busy_share
        self._clock = clock
        self._streams: dict[int, int] = {}  # tenant id -> streams open on this worker
        self._paces: dict[int, list[Pace]] = {}  # tenant id -> the paces of its started streams
        self._vtime: dict[int, float] = {}  # tenant id -> its virtual time (CPU seconds of its turns)
        self._v = 0.0  # the virtual time of the turn last given
        self._waiting: dict[int, _Waiting] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._dispatching = False  # a _dispatch is scheduled
        self._cpu = _Decayed()  # CPU seconds of the worker's messages (/ TAU_S: a share of a core)
        self._waited = _Decayed()  # seconds the turns waited
        self._turns = _Decayed()  # turns given

    @property
    def enabled(self) -> bool:
        return self.busy_share > 0

    # --- streams --------------------------------------------------------------------------------------------
    def opened(self, tenant_id: int) -> None:
        self._streams[tenant_id] = self._streams.get(tenant_id, 0) + 1

    def paced(self, tenant_id: int, pace: Pace) -> None:
        """A stream of ``tenant_id`` has started, with this pace."""
        self._paces.setdefault(tenant_id, []).append(pace)

    def closed(self, tenant_id: int, pace: Pace | None = None) -> None:
        paces = self._paces.get(tenant_id, [])
        if pace is not None and any(p is pace for p in paces):
            paces.remove(pace)
        if not paces:
            self._paces.pop(tenant_id, None)
        n = self._streams.get(tenant_id, 0) - 1
        if n > 0:
            self._streams[tenant_id] = n
        else:
            self._streams.pop(tenant_id, None)
            if not self._waiting.get(tenant_id):
                self._vtime.pop(tenant_id, None)

    @property
    def shared(self) -> bool:
        """Streams of at least two tenants are open on this worker: the paces and the turns apply."""
        return self.enabled and len(self._streams) >= 2

    # --- turns ----------------------------------------------------------------------------------------------
    async def turn(self, tenant_id: int) -> None:
        """Wait for this tenant's next turn: at once if the worker is not shared, otherwise through the queue, even
        when it is empty (so that the event loop reads the sockets between two turns)."""
        if not self.shared:
            return
        loop = asyncio.get_running_loop()
        if loop is not self._loop:  # a new event loop (tests): nothing of the old one's can be woken
            self._loop, self._waiting, self._dispatching = loop, {}, False
        turn: asyncio.Future[None] = loop.create_future()
        queue = self._waiting.setdefault(tenant_id, deque())
        if not queue:  # the tenant starts waiting: from the virtual time of the turn last given, never from earlier
            self._vtime[tenant_id] = max(self._vtime.get(tenant_id, 0.0), self._v)
        queue.append((turn, self._clock()))
        if not self._dispatching:
            self._dispatching = True
            loop.call_soon(self._dispatch)
        await turn  # cancelled while waiting: the future is cancelled with it, and _dispatch skips it

    def _dispatch(self) -> None:
        """Give one turn, to the stream that asked first of the waiting tenant with the least virtual time; then
        again on the next turn of the loop while a stream waits (after the one given this turn has run)."""
        self._dispatching = False
        best: int | None = None
        for t, queue in list(self._waiting.items()):
            while queue and queue[0][0].done():  # cancelled
                queue.popleft()
            if not queue:
                del self._waiting[t]
                if t not in self._streams:
                    self._vtime.pop(t, None)
            elif best is None or self._vtime[t] < self._vtime[best]:
                best = t
        if best is None:
            return
        turn, asked = self._waiting[best].popleft()
        now = self._clock()
        self._v = self._vtime[best]
        self._waited.add(now, max(0.0, now - asked))
        self._turns.add(now, 1.0)
        turn.set_result(None)  # its stream runs on the next turn of the loop, before the next _dispatch
        if self._loop is not None and any(self._waiting.values()):
            self._dispatching = True
            self._loop.call_soon(self._dispatch)

    def waiting(self) -> dict[int, int]:
        """Streams waiting for a turn, per tenant."""
        counts = {t: sum(1 for f, _ in q if not f.done()) for t, q in self._waiting.items()}
        return {t: n for t, n in counts.items() if n}

    def weight(self, tenant_id: int) -> int:
        """The tenant's share of the turns: its open streams less those ahead of their rate (:meth:`Pace.ahead`),
        at least one."""
        ahead = sum(1 for p in self._paces.get(tenant_id, ()) if p.ahead())
        return max(1, self._streams.get(tenant_id, 0) - ahead)

    def charge(self, tenant_id: int, seconds: float) -> None:
        """A message of ``tenant_id`` took ``seconds`` of the worker's CPU: its tenant's virtual time advances by
        them divided by its :meth:`weight`, the worker's usage by them."""
        self._cpu.add(self._clock(), seconds)
        self._vtime[tenant_id] = self._vtime.get(tenant_id, self._v) + seconds / self.weight(tenant_id)

    # --- admission ------------------------------------------------------------------------------------------
    def cpu(self) -> float:
        """The worker's recent CPU on its streams' messages, as a share of a core."""
        return self._cpu.decayed(self._clock()) / TAU_S

    def turn_wait(self) -> float:
        """The average wait of the turns given in the last second or so (seconds; 0 if fewer than one)."""
        now = self._clock()
        n = self._turns.decayed(now)
        return self._waited.decayed(now) / n if n >= 1.0 else 0.0

    def full(self) -> bool:
        """The worker no longer keeps up: its turns wait :data:`FULL_WAIT_S` on average, or its CPU is at
        ``busy_share`` of a core."""
        return self.enabled and (self.turn_wait() >= FULL_WAIT_S or self.cpu() >= self.busy_share)

    def admit(self) -> bool:
        """May a new stream open on this worker?"""
        return not self.full()
