"""What every request handler and stream shares: :class:`ServiceContext` (authentication included) and the one
rule for the bone-ratio state a session starts from.

The routers (:mod:`physiopose.service.routers`, which get the context and the caller through
:mod:`physiopose.service.deps`) and the WebSocket sessions (:mod:`physiopose.service.streams`) import this module,
and :mod:`physiopose.service.app` puts them together; nothing here imports the app.
"""

from __future__ import annotations

import asyncio
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import anyio
from fastapi import Response

from physiopose.service.auth import Authenticator, FailureLimiter
from physiopose.service.budget import Ledger, LocalLedger
from physiopose.service.clock import SYSTEM_CLOCK, Clock
from physiopose.service.db import ParticipantRecord, Principal, Storage
from physiopose.service.fairness import FairShare
from physiopose.service.settings import ServiceSettings

if TYPE_CHECKING:
    from physiopose.engine.bones import BoneRatioState
    from physiopose.service.models import BoneRatios
    from physiopose.service.sharing import Snapshot
    from physiopose.service.streams import StreamSession


class AuthThrottled(Exception):
    """Too many failed authentications from one client address."""

    def __init__(self, retry_after: float):
        super().__init__(f"retry after {retry_after:.0f} s")
        self.retry_after = retry_after


@dataclass
class ServiceContext:
    """The state of one worker process's application (``app.state.ctx``)."""

    settings: ServiceSettings
    storage: Storage
    auth: Authenticator
    db_url: str = ""
    local_streams: dict[str, StreamSession] = field(default_factory=dict)
    refine_slots: asyncio.Semaphore | None = None
    refine_executor: ThreadPoolExecutor | None = None
    refines_pending: int = 0
    failures: FailureLimiter | None = None
    fair: FairShare = field(default_factory=lambda: FairShare(0.0))
    ledger: Ledger = field(default_factory=LocalLedger)
    """The running refine jobs' prices (physiopose.service.budget), shared by the server's workers."""
    clock: Clock = SYSTEM_CLOCK
    """What the worker's timers read (physiopose.service.clock): the streams' frame-rate limit and timeouts, the
    heartbeat; ``create_app`` gives the same clock's ``monotonic`` to ``auth``, ``failures`` and ``fair``."""
    _store_limiter: anyio.CapacityLimiter | None = None

    @property
    def store_limiter(self) -> anyio.CapacityLimiter:
        """Participant stores of this worker's streams run one at a time (SQLite, which has one writer anyway) or
        four at a time (other databases), not one thread each: every stream stores every ``store_every`` frames,
        and streams that started together store together. 30 stores in 30 threads fought the event loop for the
        GIL for 20-40 ms every second (the streams' round trips with them); one store thread holds it for ~0.3 ms
        at a time."""
        if self._store_limiter is None:
            self._store_limiter = anyio.CapacityLimiter(1 if self.db_url.startswith("sqlite") else 4)
        return self._store_limiter

    async def authenticate(self, key: str | None, address: str | None = None) -> Principal | None:
        """The key's principal, or None; raises :class:`AuthThrottled` for an address with too many failures.

        A key this worker verified recently is accepted even from a throttled address (no lookup, no hash).
        """
        hit = self.auth.cached(key)
        if hit is not None:
            return hit
        address = address or "unknown"
        if self.failures is None:
            return await anyio.to_thread.run_sync(self.auth.verify, key) if key else None
        wait = self.failures.reserve(address)  # the check and the count in one step (concurrent attempts race)
        if wait is not None:
            raise AuthThrottled(wait)
        failed = False  # an error while verifying (the database down) is no failed authentication
        try:
            principal = await anyio.to_thread.run_sync(self.auth.verify, key) if key else None
            failed = principal is None
        finally:
            self.failures.release(address, failed=failed)
        return principal


@dataclass(frozen=True)
class StartingState:
    """The bone-ratio state a stream or a ``POST /v1/refine`` job starts from (:func:`starting_state`)."""

    state: BoneRatioState | None
    """None: the engine's initial ratios."""
    record: ParticipantRecord | None
    """The participant's stored record (None: no participant id, or not stored yet)."""
    resumed: bool
    """The state is the participant's stored one."""

    @property
    def base_frames(self) -> int:
        """Frames the stored state had learnt from, if the session continues it; else 0."""
        return self.record.frames_total if (self.record is not None and self.resumed) else 0

    def snapshot(self) -> Snapshot | None:
        """What the session read, for its first store (None: it does not resume, its first store replaces)."""
        return self.record.snapshot() if (self.record is not None and self.resumed) else None

    def state_dict(self) -> dict[str, Any] | None:
        """:attr:`state` as ``BoneRatioState.to_dict()`` (a resumed state exactly as stored)."""
        if self.resumed and self.record is not None:
            return self.record.state
        return None if self.state is None else self.state.to_dict()


def starting_state(
    storage: Storage,
    tenant_id: int,
    participant_id: str | None,
    bone_ratios: BoneRatios | None,
    reset: bool,
) -> StartingState:
    """Which bone-ratio state a session starts from: the ratios the request gives, else the participant's stored
    state unless ``reset``, else the engine's initial ones (blocking: call it from a worker thread).

    Raises ``ValueError`` for given ratios that are no valid state (the caller words the error).
    """
    from physiopose.engine.bones import BoneRatioState

    state = bone_ratios.to_state() if bone_ratios is not None else None
    record = storage.participants.get(tenant_id, participant_id) if participant_id is not None else None
    resumed = record is not None and state is None and not reset
    if resumed:
        assert record is not None
        state = BoneRatioState.from_dict(record.state)
    return StartingState(state, record, resumed)


def json_response(content: Any, status_code: int = 200) -> Response:
    """A compact JSON response; NaN is refused (standard JSON)."""
    return Response(
        json.dumps(content, allow_nan=False, separators=(",", ":")),
        status_code=status_code,
        media_type="application/json",
    )
