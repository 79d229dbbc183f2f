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
* A worker whose host gives it less than a core (a shared VM: 0.3-0.5 of one in issue 22's measurement) is
  overloaded, its frames queueing for seconds, long before their CPU reaches the budget. So a probe task wakes
  every :data:`PROBE_S` and measures how late it wakes; one :data:`LAG_BUSY_S` late or more *holds back* the
  tenant whose streams each use the most: all its streams wait until the loop has been on time for
  :data:`CALM_S`. While it waits its usage decays, so it is compared as it was when held: another tenant takes its
  place only once its streams each use more than that (a flooder still connecting when the lag begins), and a
  victim never swaps places with it; if the lag comes back within :data:`FORGET_S` of its release, so does its
  hold. Only one tenant waits for the lag (a first version shrank the budget while
  the loop lagged and, when the lag had other causes, held everybody back).
* A worker whose streams are all one tenant's has nobody to be fair to: nobody waits.
* On a contended worker each stream handles one message per turn of the event loop: a message already queued is
  returned without suspending, and a stream with a backlog kept the loop for all of it while the others waited.
* A new stream is refused (close 1013 ``server_busy``, retry later) while the worker's CPU usage is at its budget:
  admitting it would degrade the streams already open.

``worker_busy_share`` is the only knob, a fraction of the worker's own core (0: off). Everything here runs on the
worker's event loop (no locks); ``clock`` is injectable and the probe's samples go through :meth:`FairShare.note_lag`.
"""

from __future__ import annotations

import asyncio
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


PROBE_S = 0.02
"""How often the lag probe means to wake (seconds)."""
LAG_BUSY_S = 0.015
"""A probe this late or later means the frames queue: the heaviest tenant is held back."""
CALM_S = 3.0
"""Probes on time (under a third of :data:`LAG_BUSY_S` late) for this long release the held-back tenant."""
FORGET_S = 30.0
"""A released tenant is held back again at once if the loop lags again within this many seconds (its usage has
decayed while it waited, and the victims' streams would look the heaviest at that moment)."""
HELD_WAIT_S = 0.05
"""How often a held-back tenant's streams look again."""


class FairShare:
    """Per worker: tenants' usage, their allowances at the budget, the tenant held back while the loop lags, and
    admission of new streams."""

    def __init__(self, busy_share: float, clock: Callable[[], float] = time.monotonic):
        self.busy_share = busy_share
        self._clock = clock
        self._usage: dict[int, _Usage] = {}
        self._total = _Usage()
        self._streams: dict[int, int] = {}  # tenant id -> streams open on this worker
        self._held: int | None = None  # the tenant held back while the event loop lags
        self._held_rate = 0.0  # its usage per stream when it was held
        self._last_held: tuple[int, float, float] | None = None  # (tenant, usage per stream, released at)
        self._calm_since: float | None = None
        self._probe: asyncio.Task[None] | None = None

    @property
    def enabled(self) -> bool:
        return self.busy_share > 0

    def opened(self, tenant_id: int) -> None:
        self._streams[tenant_id] = self._streams.get(tenant_id, 0) + 1
        self._start_probe()

    def closed(self, tenant_id: int) -> None:
        n = self._streams.get(tenant_id, 0) - 1
        if n > 0:
            self._streams[tenant_id] = n
        else:
            self._streams.pop(tenant_id, None)
            self._usage.pop(tenant_id, None)
            if self._held == tenant_id:
                self._held = None

    def charge(self, tenant_id: int, seconds: float) -> None:
        """``seconds`` of the worker's time went to a frame of ``tenant_id``."""
        now = self._clock()
        self._usage.setdefault(tenant_id, _Usage(0.0, now)).add(now, seconds)
        self._total.add(now, seconds)

    # --- the event loop's lag ---------------------------------------------------------------------------------
    def note_lag(self, lag_s: float, interval_s: float) -> None:
        """One probe: the event loop woke ``lag_s`` late after ``interval_s`` (seconds). A late one holds back the
        tenant whose streams each use the most, until the loop has been on time for :data:`CALM_S`; a tenant whose
        streams come to use more each than the held one did when it was held takes its place (the held tenant's
        usage decays while it waits: it is compared as it was, so it cannot swap places with its victims)."""
        now = self._clock()
        if lag_s >= LAG_BUSY_S:
            self._calm_since = None
            last = self._last_held
            if self._held is None and last is not None and now - last[2] <= FORGET_S and last[0] in self._streams:
                self._held, self._held_rate = last[0], last[1]  # the lag is back: so is the tenant that caused it
            heaviest = self._heaviest()
            if heaviest is not None and (self._held is None or heaviest[1] > self._held_rate):
                self._held, self._held_rate = heaviest
        elif lag_s < LAG_BUSY_S / 3 and self._held is not None:
            if self._calm_since is None:
                self._calm_since = now
            elif now - self._calm_since >= CALM_S:
                self._last_held = (self._held, self._held_rate, now)
                self._held, self._calm_since = None, None

    def _heaviest(self) -> tuple[int, float] | None:
        """The tenant not held back whose open streams each use the most of the worker, and that usage per stream
        (None: fewer than two tenants here, or none uses anything)."""
        if len(self._streams) < 2:
            return None
        now = self._clock()
        per_stream = {
            t: self._usage[t].decayed(now) / n for t, n in self._streams.items() if t in self._usage and t != self._held
        }
        if not per_stream:
            return None
        tenant = max(per_stream, key=lambda t: per_stream[t])
        return (tenant, per_stream[tenant]) if per_stream[tenant] > 0 else None

    @property
    def held(self) -> int | None:
        """The tenant held back while the loop lags, if any."""
        return self._held

    def _start_probe(self) -> None:
        if not self.enabled or self._probe is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # not on an event loop (a test driving the clock itself)
            return
        self._probe = loop.create_task(self._run_probe())

    async def _run_probe(self) -> None:
        while True:
            t0 = self._clock()
            await asyncio.sleep(PROBE_S)
            elapsed = self._clock() - t0
            self.note_lag(elapsed - PROBE_S, elapsed)

    def stop(self) -> None:
        """End the probe (the worker shuts down)."""
        if self._probe is not None:
            self._probe.cancel()
            self._probe = None

    # --- shares -----------------------------------------------------------------------------------------------
    def total(self) -> float:
        return self._total.decayed(self._clock())

    def _at_budget(self) -> bool:
        return self.enabled and self.total() >= self.busy_share

    def contended(self) -> bool:
        """The worker is at its budget (its recent frames took ``busy_share`` of its core), or its loop lags."""
        return self.enabled and (self._held is not None or self.total() >= self.busy_share)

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
        """Must this tenant's streams wait? When the loop lags and it is the tenant held back, or when the worker is
        at its budget and the tenant over its allowance."""
        if not self.enabled:
            return False
        if tenant_id == self._held:
            heaviest = self._heaviest()  # (its streams ask every HELD_WAIT_S) has another come to use more?
            if heaviest is not None and heaviest[1] > self._held_rate:
                self._held, self._held_rate = heaviest
            return tenant_id == self._held
        return self._at_budget() and self.usage(tenant_id) > self.share(tenant_id)

    def wait_s(self, tenant_id: int) -> float:
        """How long until the tenant's usage has decayed to its allowance (between 5 and 250 ms: the allowance is
        checked again then, and a revocation is noticed)."""
        if tenant_id == self._held:
            return HELD_WAIT_S
        usage, share = self.usage(tenant_id), self.share(tenant_id)
        if usage <= share or share <= 0:
            return 0.005
        return min(0.25, max(0.005, TAU_S * math.log(usage / share)))

    def admit(self) -> bool:
        """May a new stream open on this worker (its CPU usage is under the budget)?"""
        return not self._at_budget()
