"""WebSocket ``/v1/stream``: one refinement session per connection (protocol in ``docs/SERVICE.md``).

Frames come as JSON text messages or, once ``started`` has offered it, as binary batches
(:mod:`physiopose.service.wire`); both are checked by the compiled checks of :mod:`physiopose.service.framecheck`
(JSON's pydantic model only answers the messages those do not accept, for its error message).

Close codes: 1000 normal end, 1003 a binary message of another format or dtype, 1007 not JSON / a binary message
of the wrong size, 1008 policy (authentication, stream limit, protocol order, idle timeout, too many rejected
messages), 1009 message too big, 1011 internal error, 1013 the worker is full (a new stream;
physiopose.service.fairness). Every other bad message gets an ``error`` message and the stream continues.

On a worker shared by streams of several tenants, each message waits for its tenant's turn, and a stream that
sends faster than the ``fps`` it declared reads its next message only when its pace allows it (the excess waits
unread in the connection, late but not dropped): physiopose.service.fairness.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import time
import uuid
from typing import TYPE_CHECKING, Any, NoReturn

import anyio
import numpy as np
import orjson
from pydantic import ValidationError
from starlette.types import Message
from starlette.websockets import WebSocket, WebSocketDisconnect, WebSocketState

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.config import RefinementConfig
from physiopose.engine.skeleton import BONE_TYPES
from physiopose.service import framecheck, metrics, wire
from physiopose.service import records as session_records
from physiopose.service.clock import SYSTEM_CLOCK, Clock
from physiopose.service.codec import to_json_scalar
from physiopose.service.context import AuthThrottled, starting_state
from physiopose.service.db import TenantGone
from physiopose.service.fairness import Pace
from physiopose.service.frames import FrameInput, parse_json_frame
from physiopose.service.models import (
    CLIENT_MESSAGE,
    MAX_SEQ,
    EndMessage,
    FrameMessage,
    StartMessage,
    format_validation_error,
    one_line,
)

if TYPE_CHECKING:
    from physiopose.engine.pipeline import FrameResult, Refiner
    from physiopose.service.context import ServiceContext
    from physiopose.service.db import Principal
    from physiopose.service.sharing import Snapshot

log = logging.getLogger("physiopose.service")

CLOSE_NORMAL = 1000
CLOSE_UNSUPPORTED = 1003
CLOSE_INVALID_PAYLOAD = 1007
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
CLOSE_INTERNAL = 1011
CLOSE_TRY_AGAIN = 1013


WORKER_HEADER = "x-physiopose-worker"
"""Response header of the WebSocket handshake naming the worker process (its pid) that serves the stream."""

_FRAMES_DETECTED = metrics.FRAMES.labels("true")  # labelled children resolved once, not per frame
_FRAMES_EMPTY = metrics.FRAMES.labels("false")


class _Closed(Exception):
    """The session is over (the close has been sent or the client is gone)."""


def api_key_from(headers: Any, query: Any) -> str | None:
    """``Authorization: Bearer <key>``, ``X-API-Key: <key>`` or (for browsers) the ``api_key`` query parameter."""
    auth = headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip()
    key = headers.get("x-api-key")
    if key:
        return key.strip()
    return query.get("api_key") or None


class TokenBucket:
    """A rate limit with bursts: ``rate`` tokens per second accrue up to ``burst``; each event takes one.

    With ``n(t)`` the tokens at time ``t`` (``clock()``, seconds) and ``t0`` the previous :meth:`take`:
    ``n(t) = min(burst, n(t0) + (t - t0) * rate)``; an event at ``t`` is allowed iff ``n(t) >= 1``, and then
    ``n(t) -= 1``. The bucket starts full: ``burst`` events at once, then ``rate`` per second. A stream's frames
    (``max_frame_rate``, ``burst = max(1, max_frame_rate * rate_burst_s)``; excess frames get ``rate_limited``).
    """

    __slots__ = ("_clock", "at", "burst", "rate", "tokens")

    def __init__(self, rate: float, burst: float, clock: Clock = SYSTEM_CLOCK):
        self.rate = rate
        self.burst = burst
        self.tokens = burst
        self._clock = clock.monotonic
        self.at = self._clock()

    def take(self) -> bool:
        """Take a token if there is one (True), else nothing (False); either way the bucket has refilled to now."""
        now = self._clock()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class StreamSession:
    def __init__(self, ctx: ServiceContext, ws: WebSocket, principal: Principal, stream_id: str):
        self.ctx = ctx
        self.settings = ctx.settings
        self.ws = ws
        self.principal = principal
        self.tenant_id = principal.tenant_id if principal is not None else -1
        self.stream_id = stream_id
        self.refiner: Refiner | None = None
        self.pace: Pace | None = None  # the frame rate it declared, once started (physiopose.service.fairness)
        self.message_frames = 1  # frames in the message being handled (what it spends of the pace)
        self.start: StartMessage | None = None
        self.participant_id: str | None = None
        self.store = False
        self.frames = 0
        self.base_frames = 0
        self.stored_frames = 0
        self.last_timestamp: float | None = None
        self.consecutive_errors = 0
        self.clock = ctx.clock
        self.frame_rate = TokenBucket(
            self.settings.max_frame_rate, max(1.0, self.settings.max_frame_rate * self.settings.rate_burst_s), ctx.clock
        )
        self.close_code: int | None = None
        self._store_task: asyncio.Task | None = None
        self._since: Snapshot | None = None  # what this session last stored (physiopose.service.sharing)
        self._scheduled_frames = 0
        self.registered = False  # holds a slot in the per-key stream count (released by ``release``)
        self.revoked = False
        self._receive_timeout: asyncio.Timeout | None = None  # the clock's timeout around the current receive
        self.max_batch_frames = wire.max_batch_frames(self.settings.max_message_bytes)
        try:  # ?record=1 (physiopose.service.records): binary batches then also build each frame's JSON payload
            self.recording = str(ws.query_params.get("record")).lower() in ("1", "true", "yes")
        except AttributeError:
            self.recording = False

    def revoke(self) -> None:
        """The stream's API key was revoked or deleted: end the stream (1008) now, or after the current message."""
        self.revoked = True
        cm = self._receive_timeout
        if cm is not None:
            try:
                cm.reschedule(asyncio.get_running_loop().time())
            except RuntimeError:  # the timeout has already expired or been left
                pass

    # --- sending ----------------------------------------------------------------------------------------------
    async def send(self, payload: dict[str, Any]) -> None:
        try:
            # orjson: ~15x faster than json.dumps on a result (33×3 floats twice); NaN goes out as null
            await self.ws.send_text(orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY).decode())
        except (WebSocketDisconnect, RuntimeError, OSError) as exc:
            raise _Closed() from exc

    async def send_bytes(self, data: bytes) -> None:
        try:
            await self.ws.send_bytes(data)
        except (WebSocketDisconnect, RuntimeError, OSError) as exc:
            raise _Closed() from exc

    async def error(self, code: str, message: str, seq: int | None = None) -> None:
        metrics.REJECTED.labels(code).inc()
        self.consecutive_errors += 1
        await self.send({"type": "error", "code": code, "message": one_line(message), "seq": seq, "fatal": False})
        if self.consecutive_errors >= self.settings.max_consecutive_errors:
            await self.fail(
                CLOSE_POLICY,
                "too_many_errors",
                f"closing after {self.consecutive_errors} consecutive rejected messages",
            )

    async def fail(self, close_code: int, code: str, message: str, seq: int | None = None) -> NoReturn:
        """Send a fatal error and close the stream with ``close_code`` (raises ``_Closed``)."""
        metrics.REJECTED.labels(code).inc()
        try:
            await self.send({"type": "error", "code": code, "message": one_line(message), "seq": seq, "fatal": True})
        except _Closed:
            pass
        await self.close(close_code, f"{code}: {message}")
        raise _Closed()

    async def release(self) -> None:
        """Store what was learnt and free this stream's slot in the per-key count (idempotent).

        Runs *before* the close frame is sent, so that a client which reconnects as soon as it sees the close
        finds its slot free and its participant's state stored.
        """
        await session_records.on_release(self)  # the record (if any) to the spool, downloadable once closed
        try:
            await asyncio.shield(self.flush())
        except Exception:  # noqa: BLE001 - a failed store must not keep the slot
            log.exception("final store of stream %s failed", self.stream_id)
        if not self.registered:
            return
        self.registered = False
        metrics.OPEN_STREAMS.dec()
        self.ctx.local_streams.pop(self.stream_id, None)
        self.ctx.fair.closed(self.principal.tenant_id, self.pace)
        try:
            await anyio.to_thread.run_sync(self.ctx.storage.close_stream, self.stream_id)
        except Exception:  # noqa: BLE001
            log.exception("unregistering stream %s failed", self.stream_id)

    async def close(self, close_code: int, reason: str = "") -> None:
        self.close_code = close_code
        reason_b = reason.encode("utf-8")[:120].decode("utf-8", "ignore")
        await self.release()
        try:
            if self.ws.application_state != WebSocketState.DISCONNECTED:
                await self.ws.close(close_code, reason_b)
        except (RuntimeError, OSError, WebSocketDisconnect):
            pass

    # --- main loop --------------------------------------------------------------------------------------------
    async def run(self) -> None:
        # the message is only an argument of _handle: while the stream waits for the next one, nothing holds the
        # last (its text, parsed lists and validated model were a quarter of an idle stream's memory)
        fair = self.ctx.fair
        while True:
            pace = self.pace  # None until the start message (which does not count)
            if pace is not None and fair.shared:
                await self._keep_pace(pace)
            msg = await self._receive()
            await fair.turn(self.tenant_id)  # at once unless the worker is shared (physiopose.service.fairness)
            c0 = time.thread_time()  # the CPU the message takes is charged to its tenant
            self.message_frames = 1
            try:
                if await self._handle(msg):
                    return
            finally:
                if fair.enabled:
                    fair.charge(self.tenant_id, time.thread_time() - c0)
                if pace is not None:
                    pace.spend(self.message_frames)

    async def _keep_pace(self, pace: Pace) -> None:
        """While this stream has read more frames than its pace allows (physiopose.service.fairness.Pace: a
        client sending faster than the fps it declared), read nothing: its messages wait in the connection (whose
        queue then stops reading the socket: the client's sends block), costing the worker nothing, and are read
        late, not dropped. Checked again at least every 250 ms, so that a revoked key is noticed."""
        while not self.revoked and (wait := pace.wait_s()) > 0:
            await self.clock.sleep(min(0.25, wait))

    async def _receive(self) -> Message:
        """The next ASGI message, within the idle (or start) timeout; ends the stream (1008) on a timeout or a
        revoked key.

        The timeout counts on the context's clock (:mod:`physiopose.service.clock`) from the moment the stream
        asks for a message: a stream whose client sent nothing for ``idle_timeout_s`` (``start_timeout_s`` before
        its start message) is closed then, not earlier. One ``asyncio.Timeout`` per receive, no task.
        """
        s = self.settings
        timeout = s.idle_timeout_s if self.refiner is not None else s.start_timeout_s
        try:
            if self.revoked:
                raise TimeoutError
            async with self.clock.timeout(timeout) as self._receive_timeout:
                return await self.ws.receive()
        except TimeoutError:
            if self.revoked:
                await self.fail(CLOSE_POLICY, "key_revoked", "the API key of this stream was revoked")
            what = "no message" if self.refiner is not None else "no start message"
            await self.fail(CLOSE_POLICY, "idle_timeout", f"{what} for {timeout:g} s")
        finally:
            self._receive_timeout = None

    async def _handle(self, msg: Message) -> bool:
        """Answer one client message; True when the session is over (disconnect or ``end``)."""
        t0 = time.perf_counter()
        if msg["type"] == "websocket.disconnect":
            self.close_code = msg.get("code")
            return True
        text = msg.get("text")
        if text is None:
            await self._binary(msg.get("bytes") or b"", t0)
            return False
        limit = self.settings.max_message_bytes
        n_bytes = len(text) if text.isascii() else len(text.encode("utf-8", "surrogatepass"))
        if n_bytes > limit:
            await self.fail(
                CLOSE_TOO_BIG, "message_too_big", f"message of {n_bytes} bytes exceeds the limit of {limit} bytes"
            )
        fast = parse_json_frame(text)  # a valid frame without the model (None: anything else, to the model)
        if fast is not None:
            await self._json_frame(fast, t0)
            return False
        try:
            m = CLIENT_MESSAGE.validate_json(text)
        except ValidationError as exc:
            await self._invalid(exc, text)
            return False
        if isinstance(m, FrameMessage):
            await self._json_frame(FrameInput.from_model(m), t0)
        elif isinstance(m, StartMessage):
            await self._start(m)
        elif isinstance(m, EndMessage):
            await self._end()
            return True
        return False

    async def _invalid(self, exc: ValidationError, text: str) -> None:
        kinds = {e.get("type") for e in exc.errors(include_url=False)}
        if "json_invalid" in kinds:
            await self.fail(CLOSE_INVALID_PAYLOAD, "invalid_json", "message is not valid JSON")
        seq = None
        kind: str | None = None
        try:
            raw = json.loads(text)
            if isinstance(raw, dict):
                # only a string names a message type ({"type": [1]} used to raise TypeError: unhashable list)
                if isinstance(raw.get("type"), str):
                    kind = raw["type"]
                # echoed only if it is one the schema accepts (an integer of 2**64 made the reply fail: 1011)
                given = raw.get("seq")
                if isinstance(given, int) and not isinstance(given, bool) and 0 <= given <= MAX_SEQ:
                    seq = given
        except ValueError:
            pass
        code = {"frame": "invalid_frame", "start": "invalid_start"}.get(kind or "", "invalid_message")
        message = format_validation_error(exc)
        if kind not in ("frame", "start", "end"):
            message = 'messages are JSON objects with "type": "start", "frame" or "end"; ' + message
        await self.error(code, message, seq)

    # --- start --------------------------------------------------------------------------------------------------
    async def _start(self, m: StartMessage) -> None:
        if self.refiner is not None:
            await self.fail(CLOSE_POLICY, "protocol_error", "the session has already started")
        if m.fps > self.settings.max_fps:
            await self.error("invalid_start", f"fps={m.fps:g} exceeds this server's limit of {self.settings.max_fps:g}")
            return
        from physiopose.engine.pipeline import Refiner

        try:
            start = await anyio.to_thread.run_sync(
                starting_state, self.ctx.storage, self.principal.tenant_id, m.participant_id, m.bone_ratios, m.reset
            )
        except ValueError as exc:
            await self.error("invalid_start", f"bone_ratios: {exc}")
            return
        resumed = start.resumed
        try:
            camera = m.camera.to_camera() if m.camera is not None else None
            refiner = Refiner(
                camera=camera,
                fps=m.fps,
                bone_ratios=start.state,
                height_m=m.height_m,
                config=RefinementConfig(prior=self.settings.prior),
            )
        except ValueError as exc:
            await self.error("invalid_start", str(exc))
            return
        self.refiner = refiner
        self.pace = Pace(refiner.fps, self.settings.rate_burst_s, self.clock.monotonic)
        if self.registered:
            self.ctx.fair.paced(self.tenant_id, self.pace)
        self.start = m
        self.participant_id = m.participant_id
        self.store = m.participant_id is not None and m.store
        self.base_frames = start.base_frames
        self._since = start.snapshot()
        self.consecutive_errors = 0
        initial = refiner.bone_ratios.to_dict()
        if self.store:
            try:
                await anyio.to_thread.run_sync(
                    self._put, initial, self.base_frames, True, limiter=self.ctx.store_limiter
                )
            except TenantGone:
                self.store = False
                await self.fail(CLOSE_POLICY, "key_revoked", "the tenant of this stream's API key was deleted")
        cam = refiner.camera.to_dict() if refiner.camera is not None else None
        await self.send(
            {
                "type": "started",
                "session_id": self.stream_id,
                "participant_id": self.participant_id,
                "resumed": resumed,
                "bone_ratios": initial,
                "camera": cam,
                "fps": refiner.fps,
                "limits": self.settings.limits(),
                "binary": wire.offer(self.settings.max_message_bytes),
            }
        )

    def _put(self, state: dict, frames_total: int, new_session: bool = False) -> None:
        assert self.participant_id is not None  # only called when self.store, which needs a participant
        self._since = self.ctx.storage.store_learnt(
            self.principal.tenant_id, self.participant_id, state, frames_total, self._since, new_session=new_session
        )

    # --- frames -------------------------------------------------------------------------------------------------
    async def _refine(self, f: FrameInput) -> FrameResult | None:
        """Refine one frame of a started session (a JSON message or one of a binary batch); None if it was
        rejected (its error has been sent)."""
        assert self.refiner is not None  # both callers end a session that has not started
        if not self.frame_rate.take():
            await self.error(
                "rate_limited", f"more than {self.settings.max_frame_rate:g} frames/s; frame dropped", f.seq
            )
            return None
        if f.timestamp_s is not None:
            if self.last_timestamp is not None and not f.timestamp_s > self.last_timestamp:
                await self.error(
                    "invalid_frame",
                    f"timestamp_s={f.timestamp_s!r} does not increase (previous {self.last_timestamp!r})",
                    f.seq,
                )
                return None
        try:
            fr = self.refiner.step(f.normalized, f.world, f.visibility)
        except ValueError as exc:
            await self.error("invalid_frame", str(exc), f.seq)
            return None
        if f.timestamp_s is not None:
            self.last_timestamp = f.timestamp_s
        self.frames += 1
        self.consecutive_errors = 0
        (_FRAMES_DETECTED if fr.detected else _FRAMES_EMPTY).inc()
        if self.store and self.frames % self.settings.store_every == 0:
            self._schedule_store()
        return fr

    def _payload(self, fr: FrameResult, f: FrameInput, t0: float) -> dict[str, Any]:
        """The JSON ``result`` message of the session's last refined frame."""
        detected = bool(fr.detected)
        return {
            "type": "result",
            "frame": self.frames - 1,
            "seq": f.seq,
            "timestamp_s": f.timestamp_s,
            "detected": detected,
            # arrays as they are: orjson writes float64 arrays itself (the same digits as lists of floats, NaN as
            # null) without a list of 99 Python floats per array
            "world": fr.world if detected else None,
            "camera_frame": fr.camera_frame if detected else None,
            "angles": {k: to_json_scalar(v) for k, v in fr.angles.items()},
            "bone_ratios": dict(zip(BONE_TYPES, np.asarray(fr.bone_ratios, dtype=float).tolist(), strict=True)),
            "swapped": [bool(fr.swapped[0]), bool(fr.swapped[1])],
            "cost": to_json_scalar(fr.cost),
            "iterations": int(fr.iterations),
            "server_ms": round((time.perf_counter() - t0) * 1000.0, 3),
        }

    async def _json_frame(self, f: FrameInput, t0: float) -> None:
        if self.refiner is None:
            await self.fail(CLOSE_POLICY, "protocol_error", 'send a "start" message before frames', f.seq)
        fr = await self._refine(f)
        if fr is None:
            return
        payload = self._payload(fr, f, t0)
        session_records.on_frame(self, f, payload)  # streams opened with ?record=1 keep their refined frames
        await self.send(payload)
        metrics.FRAME_LATENCY.observe(time.perf_counter() - t0)

    async def _binary(self, data: bytes, t0: float) -> None:
        """A binary batch of frames (:mod:`physiopose.service.wire`): each frame is refined (or rejected, with an
        ``error`` naming its place in the batch) as if sent alone, and the results go back as one binary message."""
        limit = self.settings.max_message_bytes
        if len(data) > limit:
            await self.fail(
                CLOSE_TOO_BIG, "message_too_big", f"message of {len(data)} bytes exceeds the limit of {limit} bytes"
            )
        try:
            batch = wire.decode_frames(data, self.max_batch_frames)
        except wire.WireError as exc:
            await self.fail(exc.close_code, exc.code, str(exc))
        if self.refiner is None:
            await self.fail(
                CLOSE_POLICY,
                "protocol_error",
                'send a "start" message before frames (its answer offers the binary format)',
            )
        codes, where, _ = framecheck.check_batch(
            batch.seq, batch.timestamp_s, batch.normalized, batch.world, batch.visibility
        )
        self.message_frames = batch.count  # its pace counts frames, not messages
        out = wire.ResultWriter.take(batch.itemsize)
        try:
            await self._binary_frames(batch, codes, where, out, t0)
            if out.count:
                await self.send_bytes(out.tobytes())
        finally:
            out.give_back()

    async def _binary_frames(
        self, batch: wire.FrameBatch, codes: np.ndarray, where: np.ndarray, out: wire.ResultWriter, t0: float
    ) -> None:
        for k in range(batch.count):
            raw_seq = int(batch.seq[k])
            seq = None if raw_seq == wire.NO_SEQ or codes[k] == framecheck.BAD_SEQ else raw_seq
            raw_ts = float(batch.timestamp_s[k])
            ts = None if math.isnan(raw_ts) else raw_ts
            code = int(codes[k])
            if code > framecheck.ABSENT:
                values = (batch.normalized[k], batch.world[k], batch.visibility[k])
                message = framecheck.describe(code, where[k], values, raw_seq, raw_ts)
                await self.error("invalid_frame", f"frame {k} of the batch of {batch.count}: {message}", seq)
                continue
            if code == framecheck.ABSENT:
                f = FrameInput(seq, ts, None, None, None)
            else:
                f = FrameInput(seq, ts, batch.normalized[k], batch.world[k], batch.visibility[k])
            fr = await self._refine(f)
            if fr is None:
                continue
            self._write_result(out, fr, raw_seq if seq is not None else wire.NO_SEQ, raw_ts, t0)
            if self.recording:  # the record keeps what the client was sent: the batch's float type's values
                session_records.on_frame(self, f, self._payload(sent_as(fr, out), f, t0))
            metrics.FRAME_LATENCY.observe(time.perf_counter() - t0)

    def _write_result(self, out: wire.ResultWriter, fr: FrameResult, seq: int, ts: float, t0: float) -> None:
        j = out.count
        out.frame[j] = self.frames - 1
        out.seq[j] = seq
        out.timestamp_s[j] = ts
        out.world[j] = fr.world
        out.camera_frame[j] = fr.camera_frame
        out.angles[j] = [fr.angles[name] for name in ANGLE_NAMES]
        out.bone_ratios[j] = fr.bone_ratios
        out.cost[j] = fr.cost
        out.iterations[j] = fr.iterations
        out.detected[j] = bool(fr.detected)
        out.swapped[j] = fr.swapped
        out.server_ms[j] = (time.perf_counter() - t0) * 1000.0
        out.count = j + 1

    # --- storing the participant's state ------------------------------------------------------------------------
    def _schedule_store(self) -> asyncio.Task:
        assert self.refiner is not None  # both callers store only a started session's state
        snapshot = self.refiner.bone_ratios.to_dict()
        frames = self.frames
        self._scheduled_frames = frames
        prev = self._store_task
        self._store_task = asyncio.create_task(self._store(prev, snapshot, frames))
        return self._store_task

    async def _store(self, prev: asyncio.Task | None, state: dict, frames: int) -> None:
        if prev is not None:
            await asyncio.gather(prev, return_exceptions=True)
        try:
            await anyio.to_thread.run_sync(self._put, state, self.base_frames + frames, limiter=self.ctx.store_limiter)
            self.stored_frames = max(self.stored_frames, frames)
            metrics.STATE_STORES.labels("ok").inc()
        except TenantGone:  # deleted while the stream ran: nothing more to store, the stream ends (1008)
            metrics.STATE_STORES.labels("tenant_gone").inc()
            self.store = False
            log.info("tenant %s was deleted: ending stream %s", self.principal.tenant, self.stream_id)
            self.revoke()
        except Exception:  # noqa: BLE001 - a failed store must not end the stream; the next one retries
            metrics.STATE_STORES.labels("error").inc()
            log.exception("storing participant %s (tenant %s) failed", self.participant_id, self.principal.tenant)

    async def flush(self) -> bool:
        """Store the current state if frames were refined since the last store; wait for every pending store."""
        if self.store and self.refiner is not None and self.frames > self._scheduled_frames:
            self._schedule_store()
        if self._store_task is not None:
            await asyncio.gather(self._store_task, return_exceptions=True)
        return self.store and self.stored_frames == self.frames

    async def _end(self) -> None:
        if self.refiner is None:
            await self.fail(CLOSE_POLICY, "protocol_error", 'nothing to end: send a "start" message first')
        stored = await self.flush()
        await self.send(
            {
                "type": "ended",
                "frames": self.frames,
                "stored": stored,
                "bone_ratios": self.refiner.bone_ratios.to_dict(),
            }
        )
        await self.close(CLOSE_NORMAL, "session ended")


def sent_as(fr: FrameResult, out: wire.ResultWriter) -> FrameResult:
    """``fr`` with the values of the last result written to ``out`` (rounded to its float type), for the record."""
    from dataclasses import replace

    j = out.count - 1
    if out.itemsize == 8:
        return fr
    return replace(
        fr,
        world=out.world[j].astype(float),
        camera_frame=out.camera_frame[j].astype(float),
        angles=dict(zip(ANGLE_NAMES, out.angles[j].astype(float).tolist(), strict=True)),
        bone_ratios=out.bone_ratios[j].astype(float),
        cost=float(out.cost[j]),
    )


async def stream_endpoint(websocket: WebSocket) -> None:
    ctx: ServiceContext = websocket.app.state.ctx
    await websocket.accept(headers=[(WORKER_HEADER.encode(), str(os.getpid()).encode())])
    stream_id = uuid.uuid4().hex
    session = None
    try:
        try:
            principal = await ctx.authenticate(
                api_key_from(websocket.headers, websocket.query_params),
                websocket.client.host if websocket.client else None,
            )
        except AuthThrottled as exc:
            metrics.AUTH_FAILURES.inc()
            tmp = StreamSession(ctx, websocket, None, stream_id)  # type: ignore[arg-type]
            await tmp.fail(
                CLOSE_POLICY,
                "too_many_auth_failures",
                f"too many failed authentications from this address; retry in {exc.retry_after:.0f} s",
            )
        if principal is None:
            metrics.AUTH_FAILURES.inc()
            tmp = StreamSession(ctx, websocket, None, stream_id)  # type: ignore[arg-type]
            await tmp.fail(
                CLOSE_POLICY,
                "unauthorized",
                "missing or invalid API key (send 'Authorization: Bearer <key>', 'X-API-Key: <key>' or ?api_key=<key>)",
            )
        if not ctx.fair.admit():
            metrics.REJECTED.labels("server_busy").inc()
            tmp = StreamSession(ctx, websocket, None, stream_id)  # type: ignore[arg-type]
            await tmp.fail(
                CLOSE_TRY_AGAIN,
                "server_busy",
                "this server is at capacity; the streams already open keep it: retry in a few seconds",
            )
        n_open = await anyio.to_thread.run_sync(
            ctx.storage.open_stream,
            stream_id,
            principal,
            None,
            os.getpid(),
            ctx.settings.max_streams_per_key,
            ctx.settings.stream_stale_s,
        )
        session = StreamSession(ctx, websocket, principal, stream_id)
        if n_open is None:
            await session.fail(
                CLOSE_POLICY,
                "too_many_streams",
                f"this API key already has {ctx.settings.max_streams_per_key} open streams",
            )
        session.registered = True
        ctx.local_streams[stream_id] = session
        ctx.fair.opened(principal.tenant_id)
        metrics.OPEN_STREAMS.inc()
        try:
            await session.run()
        except _Closed:
            pass
        except Exception:  # noqa: BLE001 - never let one stream take the worker down
            log.exception("stream %s failed", stream_id)
            try:
                await session.fail(
                    CLOSE_INTERNAL,
                    "internal_error",
                    "internal server error; the stream was closed and the participant's state stored",
                )
            except _Closed:
                pass
    except _Closed:
        pass
    finally:
        if session is not None:
            await session.release()  # no-op when the close already released it
            code = session.close_code
            metrics.STREAM_CLOSES.labels(str(code if code is not None else "none")).inc()
