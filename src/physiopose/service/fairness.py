"""Fair shares of a worker's time between tenants, and admission control for new streams.

One worker process refines the frames of all its streams on one event loop, in the order they arrive. A tenant
that floods (30 streams sending as fast as they can, each within its own ``max_frame_rate``) made every other
tenant's frames wait behind its own: their p99 went from 7 ms to 2.7-4.5 s, their frames were refused as
``rate_limited`` when they finally arrived together, and their streams were closed (issue 22). Per-stream limits
cannot prevent that; what is shared is the worker's time, so that is what is divided:

* Every frame's CPU time in the worker's event-loop thread (parsing, validation, the engine, the result) is
  charged to its tenant, as a decayed sum over about a second (time constant :data:`TAU_S`): a tenant's *usage*
  is the share of a second of the worker's CPU its frames took lately, and the worker's usage is their sum. CPU
  time, not wall time: on a host whose other processes take the cores, wall times grow and would read as usage.
* The worker is *at its budget* when its usage reaches ``worker_busy_share`` of its core (0.8). Then the budget
  is divided max-min fairly, weighted by each tenant's open streams on the worker (water-filling): a tenant that
  uses less than its weighted part keeps all it uses, and what it leaves is divided between the others, so a
  flooding tenant's *allowance* is the budget less what the others use, a victim with a modest load never waits,
  and a tenant cannot get more by sending faster, only by having more streams (which ``max_streams_per_key``
  bounds). The streams of a tenant over its allowance *wait*: they read no message until the tenant's usage has
  decayed to it. Waiting costs the worker nothing (dropping still cost a receive, a parse and an error reply per
  frame): the messages stay in the connection, whose bounded queue stops reading the socket, so the flooding
  client's own sends block, and its frames are late, its own streams only.
* Not done, measured: a worker whose host gives it less than a core (a shared VM: 0.3-0.5 of one in issue 22's
  measurement) is overloaded, its frames queueing for seconds, long before their CPU reaches the budget, so the
  budget never engages. Two ways of acting on the event loop's lag instead (a 20 ms probe) were tried and taken
  out: shrinking the budget while the loop lagged (when the lag had other causes it shrank below the victims' own
  load and held them back too: victims' p99 18.6 s under benchmarks/abuse_service.py's flood, 20 streams), and
  holding back the tenant whose streams each used the most (23 s; in a one-worker test with one victim stream it
  lowered the victim's worst round trip from 0.8 s to 0.4-0.6 s). On a saturated worker every stream gets about
  the same CPU, a flooding stream and a 30 frames/s one alike, so usage does not tell the flooder from its
  victims. That needs the streams' demand, which only physiopose.service.streams sees (a stream whose next message
  was already waiting when it asked, or that sends faster than its declared fps).
* A worker whose streams are all one tenant's has nobody to be fair to: nobody waits.
* On a contended worker each stream handles one message per turn of the event loop: a message already queued is
  returned without suspending, and a stream with a backlog kept the loop for all of it while the others waited.
* A new stream is refused (close 1013 ``server_busy``, retry later) while the worker's CPU usage is at its budget:
  admitting it would degrade the streams already open.

``worker_busy_share`` is the only knob, a fraction of the worker's own core (0: off). Everything here runs on the
worker's event loop (no locks); ``clock`` is a monotonic clock (seconds), injectable: the service gives
``ServiceContext.clock.monotonic`` (physiopose.service.clock), and the streams wait :meth:`FairShare.wait_s` on
that clock's ``sleep``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

TAU_S = 1.0
"""Time constant of the decayed usage sums (seconds): usage reacts within about a second."""


@dataclass
class _Usage:
    value: float = 0.0  # busy seconds per second, decayed
    at: float = 0.0

    def decayed(self, now: float) -> float:
        return self.value * math.exp(-(now - self.at) / TAU_S) if now > self.at else self.value

    def add(self, now: float, seconds: float) -> None:
        self.value = self.decayed(now) + seconds / TAU_S
        self.at = now


class FairShare:
    """Per worker: tenants' usage, their allowances at the budget, and admission of new streams."""

    def __init__(self, busy_share: float, clock: Callable[[], float] = time.monotonic):
        self.busy_share = busy_share
        self._clock = clock
        self._usage: dict[int, _Usage] = {}
        self._total = _Usage()
        self._streams: dict[int, int] = {}  # tenant id -> streams open on this worker

    @property
    def enabled(self) -> bool:
        return self.busy_share > 0

    def opened(self, tenant_id: int) -> None:
        self._streams[tenant_id] = self._streams.get(tenant_id, 0) + 1

    def closed(self, tenant_id: int) -> None:
        n = self._streams.get(tenant_id, 0) - 1
        if n > 0:
            self._streams[tenant_id] = n
        else:
            self._streams.pop(tenant_id, None)
            self._usage.pop(tenant_id, None)

    def charge(self, tenant_id: int, seconds: float) -> None:
        """``seconds`` of the worker's time went to a frame of ``tenant_id``."""
        now = self._clock()
        self._usage.setdefault(tenant_id, _Usage(0.0, now)).add(now, seconds)
        self._total.add(now, seconds)

    # --- shares -----------------------------------------------------------------------------------------------
    def total(self) -> float:
        return self._total.decayed(self._clock())

    def _at_budget(self) -> bool:
        return self.enabled and self.total() >= self.busy_share

    def contended(self) -> bool:
        """The worker is at its budget (its recent frames took ``busy_share`` of its core)."""
        return self._at_budget()

    def usage(self, tenant_id: int) -> float:
        u = self._usage.get(tenant_id)
        return 0.0 if u is None else u.decayed(self._clock())

    def _level(self) -> float:
        """The water level: per open stream, what a tenant that uses more than its part may take (inf: nobody is
        limited, the tenants' usage fits in the budget or only one tenant has streams here)."""
        now = self._clock()
        if len(self._streams) < 2:
            return math.inf
        loads = [(u.decayed(now), max(1, self._streams.get(t, 0))) for t, u in self._usage.items()]
        loads += [(0.0, n) for t, n in self._streams.items() if t not in self._usage]  # open, nothing sent yet
        remaining, weights = self.busy_share, sum(w for _, w in loads)
        if sum(u for u, _ in loads) <= remaining:
            return math.inf
        for u, w in sorted(loads, key=lambda uw: uw[0] / uw[1]):
            if u <= remaining * w / weights:  # uses less than its part: keeps what it uses
                remaining -= u
                weights -= w
            else:
                return remaining / weights
        return math.inf

    def share(self, tenant_id: int) -> float:
        """The tenant's allowance (cores) while the worker is at its budget: max-min fair, weighted by its open
        streams on this worker (inf: not limited)."""
        level = self._level()
        return level * max(1, self._streams.get(tenant_id, 0)) if math.isfinite(level) else math.inf

    def over_share(self, tenant_id: int) -> bool:
        """Must this tenant's streams wait? Only when the worker is at its budget and the tenant over its allowance."""
        return self._at_budget() and self.usage(tenant_id) > self.share(tenant_id)

    def wait_s(self, tenant_id: int) -> float:
        """How long until the tenant's usage has decayed to its allowance (between 5 and 250 ms: the allowance is
        checked again then, and a revocation is noticed)."""
        usage, share = self.usage(tenant_id), self.share(tenant_id)
        if usage <= share or share <= 0:
            return 0.005
        return min(0.25, max(0.005, TAU_S * math.log(usage / share)))

    def admit(self) -> bool:
        """May a new stream open on this worker (its CPU usage is under the budget)?"""
        return not self._at_budget()
