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
* On a contended worker each stream handles one message per turn of the event loop: a message already queued is
  returned without suspending, and a stream with a backlog kept the loop for all of it while the others waited.
* The worker is *contended* when its usage reaches ``worker_busy_share`` (0.8: 80 % of its core). Only then are
  shares enforced: each tenant's share is the budget split in proportion to its open streams on this worker (a
  tenant cannot get more by sending faster, only by having more streams, which ``max_streams_per_key`` bounds),
  and the streams of a tenant over its share *wait*: they read no message until the tenant's usage has decayed to
  its share. Waiting costs the worker nothing (dropping still cost a receive, a parse and an error reply per
  frame): the messages stay in the connection, whose bounded queue stops reading the socket, so the flooding
  client's own sends block, and its frames are late, its own streams only. Tenants within their share never wait.
* A new stream is refused (close 1013 ``server_busy``, retry later) while the worker is contended: admitting it
  would degrade the streams already open.

The usage is measured, not configured per machine: ``worker_busy_share`` is the only knob, a fraction of the
worker's own core (0: off). Everything here runs on the worker's event loop (no locks); ``clock`` is injectable.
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
    """Per worker: tenants' usage, their shares under contention, and admission of new streams."""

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

    def contended(self) -> bool:
        """The worker is at its budget (its recent frames took ``busy_share`` of its time or more)."""
        return self.enabled and self._total.decayed(self._clock()) >= self.busy_share

    def share(self, tenant_id: int) -> float:
        """The tenant's share of the budget: in proportion to its open streams on this worker."""
        total = sum(self._streams.values())
        return self.busy_share * self._streams.get(tenant_id, 0) / total if total else self.busy_share

    def usage(self, tenant_id: int) -> float:
        u = self._usage.get(tenant_id)
        return 0.0 if u is None else u.decayed(self._clock())

    def over_share(self, tenant_id: int) -> bool:
        """Must this tenant's streams wait? Only when the worker is contended and the tenant is over its share."""
        return self.contended() and self.usage(tenant_id) >= self.share(tenant_id)

    def wait_s(self, tenant_id: int) -> float:
        """How long until the tenant's usage has decayed to its share (between 5 and 250 ms: the share is checked
        again then, and a revocation is noticed)."""
        usage, share = self.usage(tenant_id), self.share(tenant_id)
        if usage <= share or share <= 0:
            return 0.005
        return min(0.25, max(0.005, TAU_S * math.log(usage / share)))

    def admit(self) -> bool:
        """May a new stream open on this worker (it is not contended)?"""
        return not self.contended()
