"""The service's timers against a clock the test moves (physiopose.service.clock): no server, no waiting.

Each behaviour is checked at its deadline: just before it nothing has happened, at it the thing has. ``EPS`` is a
power of two so that ``deadline - EPS`` and ``deadline`` are exact in floating point.
"""

from __future__ import annotations

import asyncio
import json
import logging
import threading
from typing import Any

import pytest
from fake_clock import FakeClock, wait_for
from service_helpers import make_key
from starlette.websockets import WebSocketState

from physiopose.service.app import _heartbeat
from physiopose.service.auth import Authenticator, FailureLimiter, parse_key
from physiopose.service.clock import SYSTEM_CLOCK, Clock, SystemClock
from physiopose.service.context import ServiceContext
from physiopose.service.db import Principal, Storage
from physiopose.service.settings import ServiceSettings
from physiopose.service.streams import StreamSession, TokenBucket

EPS = 2.0**-20
T0 = 1000.0  # FakeClock's start

PRINCIPAL = Principal(tenant_id=1, tenant="clinic", api_key_id=7, key_id="0123456789ab")


async def until(condition, what: str = "the condition", guard_s: float = 30.0) -> None:
    """Let the event loop (and its worker threads) run until ``condition()``; ``guard_s`` real seconds only fail a
    test that would hang."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + guard_s
    while not condition():
        if loop.time() > deadline:
            raise AssertionError(f"{what} did not happen within {guard_s:g} s")
        await asyncio.sleep(0.001)


async def settle(turns: int = 200) -> None:
    """Give the event loop ``turns`` turns: whatever is due without a thread has happened by then."""
    for _ in range(turns):
        await asyncio.sleep(0)


# --- the clocks themselves ---------------------------------------------------------------------------------
def test_the_system_clock_is_the_standard_librarys():
    import time

    assert isinstance(SYSTEM_CLOCK, Clock) and isinstance(FakeClock(), Clock)
    assert SystemClock.monotonic is time.monotonic and SystemClock.time is time.time
    assert SystemClock.sleep is asyncio.sleep and SystemClock.timeout is asyncio.timeout

    async def main() -> None:
        async with SYSTEM_CLOCK.timeout(0) as cm:  # an asyncio.Timeout: expired at once
            assert isinstance(cm, asyncio.Timeout)
            await asyncio.Event().wait()

    with pytest.raises(TimeoutError):
        asyncio.run(main())


def test_a_fake_sleep_ends_at_its_deadline_and_not_before():
    async def main() -> None:
        clock = FakeClock()
        done = asyncio.create_task(clock.sleep(5.0))
        await until(lambda: clock.pending("sleep") == [T0 + 5.0])
        clock.advance(5.0 - EPS)
        await settle()
        assert not done.done() and clock.pending() == [T0 + 5.0]
        clock.advance(EPS)
        await asyncio.wait_for(done, 30)
        assert clock.pending() == [] and clock.monotonic() == T0 + 5.0
        assert clock.time() - clock.monotonic() == FakeClock().time() - T0  # wall time moves with it
        await clock.sleep(0)  # nothing to wait for
        with pytest.raises(ValueError, match="does not go back"):
            clock.advance(-1.0)

    asyncio.run(main())


def test_a_fake_timeout_cancels_its_block_at_its_deadline():
    async def main() -> None:
        clock = FakeClock()
        never = asyncio.Event()

        async def blocked() -> None:
            async with clock.timeout(2.0):
                await never.wait()

        task = asyncio.create_task(blocked())
        await until(lambda: clock.pending("timeout") == [T0 + 2.0])
        clock.advance(2.0 - EPS)
        await settle()
        assert not task.done()
        clock.advance(EPS)
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(task, 30)
        # a block that ends in time leaves nothing behind, and later advances do not touch it
        async with clock.timeout(1.0):
            await clock.sleep(0)
        assert clock.pending() == []
        clock.advance(10.0)

    asyncio.run(main())


def test_the_fake_clock_wakes_a_loop_in_another_thread():
    """How the server tests use it: uvicorn's loop in a thread sleeps on the clock, the test thread advances it."""
    clock = FakeClock()
    woke: list[float] = []
    thread = threading.Thread(target=lambda: asyncio.run(clock.sleep(3.0)) or woke.append(clock.monotonic()))
    thread.start()
    wait_for(lambda: clock.pending("sleep"), what="the thread's sleep")
    clock.advance(3.0)
    thread.join(30)
    assert woke == [T0 + 3.0]


# --- the stream's frame-rate limit -------------------------------------------------------------------------
def test_the_token_bucket_allows_a_burst_then_refills_at_its_rate():
    clock = FakeClock()
    bucket = TokenBucket(rate=20.0, burst=20.0, clock=clock)
    assert [bucket.take() for _ in range(21)] == [True] * 20 + [False]  # full at the start: the burst, no more
    clock.advance(0.25 - EPS)  # 5 tokens minus a hair: 4 frames
    assert [bucket.take() for _ in range(5)] == [True] * 4 + [False]
    clock.advance(EPS)  # the hair makes the fifth token whole
    assert bucket.take() and not bucket.take()
    clock.advance(3600.0)  # an hour of silence refills to the burst, not beyond
    assert sum(bucket.take() for _ in range(100)) == 20
    one = TokenBucket(rate=2.0, burst=1.0, clock=clock)  # burst 1: one frame per 1/rate
    assert one.take() and not one.take()
    clock.advance(0.5)
    assert one.take() and not one.take()


def test_a_stream_takes_its_tokens_on_the_contexts_clock():
    clock = FakeClock()
    ctx = ServiceContext(ServiceSettings(max_frame_rate=10.0, rate_burst_s=0.5), None, None, clock=clock)  # type: ignore[arg-type]
    session = StreamSession(ctx, _Socket(), PRINCIPAL, "s")
    assert session.frame_rate.burst == 5.0 and session.frame_rate.rate == 10.0
    assert sum(session.frame_rate.take() for _ in range(10)) == 5
    clock.advance(0.1)
    assert session.frame_rate.take() and not session.frame_rate.take()


# --- failed authentications and the key cache ------------------------------------------------------------
def test_a_failure_counts_for_exactly_the_window():
    clock = FakeClock()
    limiter = FailureLimiter(2, window_s=60.0, clock=clock.monotonic)
    for _ in range(2):
        assert limiter.reserve("a") is None
        limiter.release("a", failed=True)
    assert limiter.blocked("a") == 60.0 and limiter.reserve("a") == 60.0
    clock.advance(60.0 - EPS)
    assert limiter.blocked("a") == 1.0 and limiter.reserve("a") == 1.0  # a hair left: "retry in 1 s" at least
    clock.advance(EPS)
    assert limiter.blocked("a") is None and limiter.reserve("a") is None


def test_a_verified_key_is_trusted_for_cache_s(tmp_path):
    """The cache is also the revocation delay: a revoked key still works for what is left of its ``cache_s``."""
    db_url = f"sqlite:///{tmp_path / 'keys.sqlite3'}"
    key = make_key(db_url, "clinic")
    clock = FakeClock()
    storage = Storage(db_url)
    try:
        auth = Authenticator(storage, cache_s=30.0, clock=clock.monotonic)
        assert auth.cached(key) is None
        principal = auth.verify(key)
        assert principal is not None and principal.tenant == "clinic"
        assert storage.revoke_key(parse_key(key)[0])
        clock.advance(30.0 - EPS)
        assert auth.cached(key) == principal and auth.verify(key) == principal  # not looked up again
        clock.advance(EPS)
        assert auth.cached(key) is None and auth.verify(key) is None  # looked up: revoked
    finally:
        storage.close()


# --- the stream's start and idle timeouts ------------------------------------------------------------------
class _Socket:
    """A WebSocket whose client says only what the test puts in ``inbox``; records what the server sends."""

    query_params: dict[str, str] = {}

    def __init__(self) -> None:
        self.inbox: asyncio.Queue[dict[str, Any]] | None = None
        self.sent: list[dict[str, Any]] = []
        self.closed: tuple[int, str] | None = None
        self.application_state = WebSocketState.CONNECTED

    def say(self, message: dict[str, Any]) -> None:
        if self.inbox is None:
            self.inbox = asyncio.Queue()
        self.inbox.put_nowait({"type": "websocket.receive", "text": json.dumps(message)})

    async def receive(self) -> dict[str, Any]:
        if self.inbox is None:
            self.inbox = asyncio.Queue()
        return await self.inbox.get()

    async def send_text(self, text: str) -> None:
        self.sent.append(json.loads(text))

    async def close(self, code: int, reason: str = "") -> None:
        self.closed = (code, reason)
        self.application_state = WebSocketState.DISCONNECTED


def _session(clock: FakeClock, **settings: Any) -> tuple[StreamSession, _Socket]:
    ws = _Socket()
    ctx = ServiceContext(ServiceSettings(prior="none", **settings), None, None, clock=clock)  # type: ignore[arg-type]
    return StreamSession(ctx, ws, PRINCIPAL, "stream-1"), ws  # type: ignore[arg-type]


def test_a_stream_without_a_start_message_is_closed_at_start_timeout_s():
    async def main() -> None:
        clock = FakeClock()
        session, ws = _session(clock, start_timeout_s=15.0, idle_timeout_s=60.0)
        task = asyncio.create_task(session.run())
        await until(lambda: clock.pending("timeout") == [T0 + 15.0], "the receive")
        clock.advance(15.0 - EPS)
        await settle()
        assert not task.done() and ws.closed is None and ws.sent == []
        clock.advance(EPS)
        await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), 30)
        assert ws.closed == (1008, "idle_timeout: no start message for 15 s")
        error = {"type": "error", "code": "idle_timeout", "message": "no start message for 15 s", "fatal": True}
        assert ws.sent == [{**error, "seq": None}]
        assert clock.pending() == []

    asyncio.run(main())


def test_an_idle_stream_is_closed_idle_timeout_s_after_its_last_message():
    async def main() -> None:
        clock = FakeClock()
        session, ws = _session(clock, start_timeout_s=15.0, idle_timeout_s=60.0)
        task = asyncio.create_task(session.run())
        ws.say({"type": "start", "fps": 30})
        await until(lambda: ws.sent and clock.pending("timeout"), "the started message")
        assert ws.sent[-1]["type"] == "started" and clock.pending("timeout") == [T0 + 60.0]
        clock.advance(45.0)
        ws.say({"type": "video"})  # any message restarts the count, a rejected one too
        await until(lambda: len(ws.sent) == 2 and clock.pending("timeout") == [T0 + 105.0], "the error")
        assert ws.sent[-1]["code"] == "invalid_message" and not ws.sent[-1]["fatal"]
        clock.advance(60.0 - EPS)  # 105 s after the start, 60 s less a hair after the last message
        await settle()
        assert not task.done() and ws.closed is None
        clock.advance(EPS)
        await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), 30)
        assert ws.closed == (1008, "idle_timeout: no message for 60 s")
        assert ws.sent[-1] == {
            "type": "error",
            "code": "idle_timeout",
            "message": "no message for 60 s",
            "seq": None,
            "fatal": True,
        }

    asyncio.run(main())


def test_a_revoked_streams_receive_ends_at_once_whatever_the_clock():
    async def main() -> None:
        clock = FakeClock()
        session, ws = _session(clock)
        task = asyncio.create_task(session.run())
        await until(lambda: clock.pending("timeout"), "the receive")
        session.revoke()  # the clock does not move: the timeout is expired through asyncio.Timeout.reschedule
        await asyncio.wait_for(asyncio.gather(task, return_exceptions=True), 30)
        assert ws.closed is not None and ws.closed[0] == 1008 and ws.closed[1].startswith("key_revoked")
        assert clock.monotonic() == T0

    asyncio.run(main())


# --- the heartbeat -----------------------------------------------------------------------------------------
class _Stream:
    def __init__(self, api_key_id: int):
        self.principal = Principal(1, "clinic", api_key_id, f"{api_key_id:012d}")
        self.revoked = False

    def revoke(self) -> None:
        self.revoked = True


class _Storage:
    def __init__(self) -> None:
        self.rounds: list[list[str]] = []
        self.invalid: set[int] = set()
        self.broken = False

    def heartbeat_streams(self, stream_ids: list[str]) -> None:
        if self.broken:
            raise ConnectionError("the database is down")
        self.rounds.append(stream_ids)

    def invalid_key_ids(self, key_ids: list[int]) -> set[int]:
        return self.invalid & set(key_ids)


class _Auth:
    def __init__(self) -> None:
        self.forgotten: list[set[int]] = []

    def cached_key_ids(self) -> set[int]:
        return {3}

    def forget(self, key_ids: set[int]) -> None:
        self.forgotten.append(key_ids)


def test_the_heartbeat_runs_every_stream_heartbeat_s_and_ends_revoked_keys_streams(caplog):
    async def main() -> None:
        clock = FakeClock()
        storage, auth = _Storage(), _Auth()
        ctx = ServiceContext(ServiceSettings(stream_heartbeat_s=10.0), storage, auth, clock=clock)  # type: ignore[arg-type]
        a, b = _Stream(1), _Stream(2)
        ctx.local_streams.update({"s-b": b, "s-a": a})  # type: ignore[dict-item]
        beat = asyncio.create_task(_heartbeat(ctx))
        try:
            # the first round one period after the start, not before
            await until(lambda: clock.pending("sleep") == [T0 + 10.0], "the first sleep")
            clock.advance(10.0 - EPS)
            await settle()
            assert storage.rounds == [] and clock.pending("sleep") == [T0 + 10.0]
            clock.advance(EPS)
            await until(lambda: clock.pending("sleep") == [T0 + 20.0], "the second sleep")
            assert storage.rounds == [["s-a", "s-b"]] and auth.forgotten == []
            # key 2 revoked, key 3 (only in the cache) deleted: b ends, a goes on, both are forgotten
            storage.invalid = {2, 3}
            clock.advance(10.0)
            await until(lambda: clock.pending("sleep") == [T0 + 30.0], "the third sleep")
            assert len(storage.rounds) == 2 and b.revoked and not a.revoked and auth.forgotten == [{2, 3}]
            # a failed round is logged; the next one is a period later as usual
            storage.broken = True
            with caplog.at_level(logging.ERROR, logger="physiopose.service"):
                clock.advance(10.0)
                await until(lambda: clock.pending("sleep") == [T0 + 40.0], "the sleep after the failure")
            assert "stream heartbeat failed" in caplog.text and len(storage.rounds) == 2
            storage.broken = False
            clock.advance(10.0)
            await until(lambda: len(storage.rounds) == 3, "the round after the failure")
        finally:
            beat.cancel()
            await asyncio.gather(beat, return_exceptions=True)

    asyncio.run(main())
