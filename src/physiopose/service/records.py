"""A bounded record of the frames a stream refined, kept for download after the stream ends.

Only streams opened with ``/v1/stream?record=1`` (the device page does) are recorded: every *refined* frame's
input landmarks, refined landmarks (hip-centred and camera frame) and body angles, up to
:data:`MAX_FRAMES` frames per stream, :data:`MAX_WORKER_FRAMES` frames held in memory by all the recording
streams of a worker process, and :data:`MAX_KEY_BYTES` of spool per API key (its finished records and its live
ones). Beyond any of them later frames are not recorded, the record says ``truncated`` and why
(``truncated_reason``), and the stream gets one non-fatal ``error`` message ``record_truncated``; the stream itself
goes on.

When the stream ends (``end``, disconnect, error close, revocation) the record is written to a private spool
folder (mode 0700, files 0600) as ``<session id>.npz``, where every worker process of the host finds it, and is
deleted after :data:`TTL_S` seconds. The download endpoints (:mod:`physiopose.service.routers.sessions`) turn it
into files with :mod:`physiopose.io`'s own writers (:func:`render_download`: landmark CSV, TRC, MOT), for the
tenant whose key streamed it only.

Two hooks in :mod:`physiopose.service.streams` feed it: :func:`on_frame` after each refined frame and
:func:`on_release` when the stream releases its slot.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import logging
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.skeleton import N_LANDMARKS

log = logging.getLogger("physiopose.service")


def _env_int(name: str, default: int) -> int:
    try:
        return max(0, int(os.environ.get(name, default)))
    except ValueError:
        return default


MAX_FRAMES = _env_int("PHYSIOPOSE_RECORD_MAX_FRAMES", 18000)
"""Frames recorded per stream (10 minutes at 30 frames/s, about 58 MiB in memory while the stream runs)."""
MAX_WORKER_FRAMES = _env_int("PHYSIOPOSE_RECORD_WORKER_FRAMES", 72000)
"""Frames all the recording streams of one worker process may hold in memory together (about 230 MiB)."""
MAX_KEY_BYTES = _env_int("PHYSIOPOSE_RECORD_KEY_BYTES", 512 * 1024 * 1024)
"""Spool one API key's records may take together: its finished records (until they expire) and, on this worker,
its live ones (3,505 B per frame: 512 MiB is ~153,000 frames, 85 minutes at 30 frames/s). Before issue 22 nothing
bounded it: 32 streams of a key could leave ~2 GB an hour."""
TTL_S = _env_int("PHYSIOPOSE_RECORD_TTL_S", 3600)
"""Seconds a finished session's record stays downloadable."""
ENV_DIR = "PHYSIOPOSE_RECORD_DIR"
SESSION_ID = re.compile(r"^[0-9a-f]{32}$")
BYTES_PER_FRAME = 8 * (N_LANDMARKS * (3 + 3 + 1 + 3 + 3) + len(ANGLE_NAMES) + 1)
"""Bytes one recorded frame takes, in memory and in its file (float64: normalized, world, visibility, refined in
both frames, the angles and the time)."""
NPZ_OVERHEAD = 4096
"""Bytes of a record's file beyond its frames (the zip and array headers and the metadata: ~2.3 KiB)."""
TRUNCATED_BECAUSE = {
    "stream_frames": "this stream's limit of {n} frames (PHYSIOPOSE_RECORD_MAX_FRAMES)",
    "worker_frames": "this worker's limit of {n} frames in all its records (PHYSIOPOSE_RECORD_WORKER_FRAMES)",
    "key_bytes": "this API key's records fill its {n} MiB of spool (PHYSIOPOSE_RECORD_KEY_BYTES)",
}
"""``truncated_reason`` of a record → why, for the ``record_truncated`` message."""


class RecordError(Exception):
    """No such record for this tenant (404), or the spool folder is unusable."""


@dataclass
class SessionRecord:
    """The refined frames of one stream, in order (only frames the service refined: rejected ones are absent)."""

    session_id: str
    tenant_id: int
    tenant: str
    fps: float
    width: int | None
    height: int | None
    participant_id: str | None
    api_key_id: int = -1
    key_spooled: int = 0
    """Bytes of this key's finished records in the spool when the record opened."""
    started_at: float = field(default_factory=time.time)
    time_s: list[float] = field(default_factory=list)
    detected: list[bool] = field(default_factory=list)
    normalized: list[np.ndarray] = field(default_factory=list)
    world: list[np.ndarray] = field(default_factory=list)
    visibility: list[np.ndarray] = field(default_factory=list)
    refined: list[np.ndarray] = field(default_factory=list)
    refined_camera: list[np.ndarray] = field(default_factory=list)
    angles: list[np.ndarray] = field(default_factory=list)
    truncated: bool = False
    truncated_reason: str | None = None
    timestamps: bool = True  # every frame carried a timestamp_s

    def __len__(self) -> int:
        return len(self.time_s)

    def add(self, message: Any, result: dict[str, Any]) -> None:
        """Record one refined frame: the client's ``frame`` message and the ``result`` payload sent back for it."""
        nan3 = np.full((N_LANDMARKS, 3), np.nan)
        timestamp_s = result.get("timestamp_s")
        if timestamp_s is None:
            self.timestamps = False
        self.time_s.append(float(timestamp_s) if timestamp_s is not None else int(result["frame"]) / self.fps)
        detected = bool(result["detected"])
        self.detected.append(detected)
        if message.normalized is None:
            self.normalized.append(nan3)
            self.world.append(nan3)
            self.visibility.append(np.full(N_LANDMARKS, np.nan))
        else:
            n = np.full((N_LANDMARKS, 3), np.nan)
            n[:, :2] = np.array([p[:2] for p in message.normalized], dtype=float)
            self.normalized.append(n)
            self.world.append(np.array(message.world, dtype=float))
            self.visibility.append(np.array(message.visibility, dtype=float))
        # the JSON payload's lists (None for NaN) back to arrays: exactly what the client was sent
        self.refined.append(np.array(result["world"], dtype=float) if detected else nan3)
        self.refined_camera.append(np.array(result["camera_frame"], dtype=float) if detected else nan3)
        angles = result["angles"]
        self.angles.append(np.array([np.nan if angles.get(k) is None else angles[k] for k in ANGLE_NAMES], dtype=float))

    def cut(self, frames: int) -> None:
        """Keep the first ``frames`` frames only."""
        for name in ("time_s", "detected", "normalized", "world", "visibility", "refined", "refined_camera", "angles"):
            del getattr(self, name)[frames:]

    def arrays(self) -> dict[str, np.ndarray]:
        T = len(self)
        if not self.timestamps:  # a timestamp only on some frames: the frame clock for all
            self.time_s = [i / self.fps for i in range(T)]

        def stack(rows: list[np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
            return np.stack(rows) if rows else np.zeros((0, *shape))

        return {
            "time_s": np.asarray(self.time_s, dtype=float),
            "detected": np.asarray(self.detected, dtype=bool),
            "normalized": stack(self.normalized, (N_LANDMARKS, 3)),
            "world": stack(self.world, (N_LANDMARKS, 3)),
            "visibility": stack(self.visibility, (N_LANDMARKS,)),
            "refined": stack(self.refined, (N_LANDMARKS, 3)),
            "refined_camera": stack(self.refined_camera, (N_LANDMARKS, 3)),
            "angles": stack(self.angles, (len(ANGLE_NAMES),)),
        }

    def meta(self) -> dict[str, Any]:
        return {
            "session_id": self.session_id,
            "tenant_id": self.tenant_id,
            "tenant": self.tenant,
            "fps": self.fps,
            "width": self.width,
            "height": self.height,
            "participant_id": self.participant_id,
            "started_at": self.started_at,
            "truncated": self.truncated,
            "truncated_reason": self.truncated_reason,
            "api_key_id": self.api_key_id,
        }


@dataclass
class FinishedRecord:
    """A record as read back from the spool (what the download endpoints use)."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def frames(self) -> int:
        return int(self.arrays["time_s"].shape[0])

    def summary(self) -> dict[str, Any]:
        """Frames, duration and each angle's range of motion over the frames with a person."""
        a = self.arrays
        t = a["time_s"]
        det = a["detected"]
        rom: dict[str, Any] = {}
        for k, name in enumerate(ANGLE_NAMES):
            v = a["angles"][det, k] if det.any() else np.zeros(0)
            v = v[np.isfinite(v)]
            rom[name] = (
                {"min": float(np.min(v)), "max": float(np.max(v)), "range": float(np.ptp(v))} if v.size else None
            )
        m = self.meta
        return {
            "session_id": m["session_id"],
            "participant_id": m["participant_id"],
            "frames": self.frames,
            "frames_detected": int(det.sum()),
            "duration_s": float(t[-1] - t[0]) if t.size > 1 else 0.0,
            "fps": m["fps"],
            "truncated": bool(m["truncated"]),
            "truncated_reason": m.get("truncated_reason"),
            "range_of_motion_deg": rom,
        }


# --- the worker's live records (touched by the event loop only) -----------------------------------------------
_live: dict[str, SessionRecord] = {}
_declined: set[str] = set()  # streams already found not to ask for a record
_live_key_frames: dict[int, int] = {}  # frames of the live records by API key id
_notices: set[asyncio.Task] = set()


def _live_frames() -> int:
    return sum(len(r) for r in _live.values())


def _wants_record(session: Any) -> bool:
    try:
        value = session.ws.query_params.get("record")
    except AttributeError:
        return False
    return str(value).lower() in ("1", "true", "yes")


def _open(session: Any) -> SessionRecord | None:
    if session.stream_id in _declined:
        return None
    if not _wants_record(session) or session.refiner is None:
        _declined.add(session.stream_id)
        return None
    cam = session.refiner.camera
    key = int(getattr(session.principal, "api_key_id", -1))
    rec = SessionRecord(
        session_id=session.stream_id,
        tenant_id=int(session.principal.tenant_id),
        tenant=str(session.principal.tenant),
        fps=float(session.refiner.fps),
        width=int(cam.width) if cam is not None and cam.width else None,
        height=int(cam.height) if cam is not None and cam.height else None,
        participant_id=session.participant_id,
        api_key_id=key,
        key_spooled=key_spool_bytes(key),
    )
    _live[session.stream_id] = rec
    return rec


def _truncation(rec: SessionRecord) -> str | None:
    """Why the next frame is not recorded, or None."""
    if len(rec) >= MAX_FRAMES:
        return "stream_frames"
    if _live_frames() >= MAX_WORKER_FRAMES:
        return "worker_frames"
    live = _live_key_frames.get(rec.api_key_id, 0) + 1
    if rec.key_spooled + NPZ_OVERHEAD + live * BYTES_PER_FRAME > MAX_KEY_BYTES:
        return "key_bytes"
    return None


def _why(reason: str) -> str:
    n = {"stream_frames": MAX_FRAMES, "worker_frames": MAX_WORKER_FRAMES, "key_bytes": MAX_KEY_BYTES >> 20}[reason]
    return TRUNCATED_BECAUSE[reason].format(n=n)


def _notify(session: Any, rec: SessionRecord, seq: int | None) -> None:
    """Tell the stream once, without stopping it, that its record stops here (sent after this frame's result)."""
    send = getattr(session, "send", None)
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:  # not on the event loop (a direct call in a test): nobody to tell
        return
    if send is None or rec.truncated_reason is None:
        return
    message = {
        "type": "error",
        "code": "record_truncated",
        "message": f"the session record stops at {len(rec)} frames: {_why(rec.truncated_reason)}; the stream goes on",
        "seq": seq,
        "fatal": False,
    }

    async def tell() -> None:
        with contextlib.suppress(Exception):  # the stream closed meanwhile
            await send(message)

    task = loop.create_task(tell())
    _notices.add(task)
    task.add_done_callback(_notices.discard)


def on_frame(session: Any, message: Any, result: dict[str, Any]) -> None:
    """Hook: ``session`` (a ``StreamSession``) refined the ``frame`` ``message`` and answers ``result``."""
    rec = _live.get(session.stream_id)
    if rec is None:
        rec = _open(session)
        if rec is None:
            return
    if rec.truncated:
        return
    reason = _truncation(rec)
    if reason is not None:
        rec.truncated, rec.truncated_reason = True, reason
        log.info("session record %s truncated at %d frames (%s)", rec.session_id, len(rec), reason)
        _notify(session, rec, getattr(message, "seq", None))
        return
    rec.add(message, result)
    _live_key_frames[rec.api_key_id] = _live_key_frames.get(rec.api_key_id, 0) + 1


async def on_release(session: Any) -> None:
    """Hook: the stream ends; write its record (if any) to the spool, off the event loop."""
    import anyio

    _declined.discard(session.stream_id)
    rec = _live.pop(session.stream_id, None)
    if rec is None:
        return
    left = _live_key_frames.get(rec.api_key_id, 0) - len(rec)
    if left > 0:
        _live_key_frames[rec.api_key_id] = left
    else:
        _live_key_frames.pop(rec.api_key_id, None)
    if len(rec) == 0:
        return
    try:
        await anyio.to_thread.run_sync(write_spool, rec)
    except Exception:  # noqa: BLE001 - a failed record must not break the stream's close
        log.exception("writing the record of session %s failed", rec.session_id)


# --- the spool ------------------------------------------------------------------------------------------------
def spool_dir() -> Path:
    """The private folder of finished records (``$PHYSIOPOSE_RECORD_DIR``, else one per user in the temp dir)."""
    env = os.environ.get(ENV_DIR)
    d = Path(env) if env else Path(tempfile.gettempdir()) / f"physiopose-sessions-{os.getuid()}"
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = d.lstat()
    if d.is_symlink() or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise RecordError(f"session record folder {d} must be a folder of this user with mode 0700")
    return d


def purge(now: float | None = None) -> int:
    """Delete finished records older than :data:`TTL_S`; returns how many."""
    now = time.time() if now is None else now
    n = 0
    for f in spool_dir().glob("*.npz"):
        with contextlib.suppress(OSError):
            if now - f.stat().st_mtime > TTL_S:
                f.unlink()
                n += 1
    return n


def _record_path(d: Path, api_key_id: int, session_id: str) -> Path:
    return d / f"k{api_key_id}-{session_id}.npz"  # the key in the name: its spool is summed without opening files


def key_spool_bytes(api_key_id: int, now: float | None = None) -> int:
    """Bytes of the key's finished records that have not expired (every worker's: they share the spool)."""
    now = time.time() if now is None else now
    total = 0
    for f in spool_dir().glob(f"k{api_key_id}-*.npz"):
        with contextlib.suppress(OSError):
            st = f.stat()
            if now - st.st_mtime <= TTL_S:
                total += st.st_size
    return total


@contextlib.contextmanager
def _spool_lock(d: Path):  # type: ignore[no-untyped-def]
    """Exclusive among the workers of the host: a key's total is checked and its record written in one step."""
    fd = os.open(d / ".lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def write_spool(rec: SessionRecord) -> Path | None:
    """Write the record to the spool, cut to what its key's :data:`MAX_KEY_BYTES` leaves (``truncated_reason``
    ``key_bytes``); None if not one frame fits."""
    import json

    d = spool_dir()
    purge()
    with _spool_lock(d):
        fit = (MAX_KEY_BYTES - key_spool_bytes(rec.api_key_id) - NPZ_OVERHEAD) // BYTES_PER_FRAME
        if fit < len(rec):
            rec.cut(max(0, fit))
            rec.truncated, rec.truncated_reason = True, "key_bytes"
            log.info("session record %s cut to %d frames (its key's spool is full)", rec.session_id, len(rec))
        if len(rec) == 0:
            return None
        path = _record_path(d, rec.api_key_id, rec.session_id)
        tmp = d / f".{rec.session_id}.tmp.npz"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            # an Any-typed mapping: NumPy 2's stubs type **kwds so that a dict of arrays seems to hit allow_pickle
            arrays: dict[str, Any] = dict(rec.arrays())
            np.savez(fh, meta=np.array(json.dumps(rec.meta())), **arrays)
        os.replace(tmp, path)
    return path


def load(session_id: str, tenant_id: int) -> FinishedRecord:
    """The finished record ``session_id`` of tenant ``tenant_id``; :class:`RecordError` if there is none."""
    import json

    if not SESSION_ID.match(session_id):
        raise RecordError("no such session record")
    d = spool_dir()
    found = sorted(d.glob(f"k*-{session_id}.npz"))  # (session ids are unique: one file at most)
    path = found[0] if found else d / f"{session_id}.npz"  # a record of an older release: no key in its name
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError):
        raise RecordError("no such session record") from None
    if meta.get("tenant_id") != tenant_id or time.time() - path.stat().st_mtime > TTL_S:
        raise RecordError("no such session record")  # another tenant's: the same answer as missing
    return FinishedRecord(meta, arrays)


# --- downloads ------------------------------------------------------------------------------------------------
DOWNLOADS = {
    "landmarks.csv": "text/csv",
    "landmarks.csv.meta.json": "application/json",
    "refined.trc": "text/plain",
    "angles.mot": "text/plain",
}
"""The files a finished record can be downloaded as → their media type."""


def render_download(rec: FinishedRecord, name: str) -> bytes:
    """The file ``name`` (one of :data:`DOWNLOADS`) of a finished record, written by :mod:`physiopose.io`'s writers
    (as ``physiopose run`` writes them). ValueError for a record without frames."""
    from physiopose import io as pio
    from physiopose.engine.skeleton import LANDMARK_NAMES

    if name not in DOWNLOADS:
        raise KeyError(name)
    a, m = rec.arrays, rec.meta
    if rec.frames == 0:
        raise ValueError("the session has no refined frame")
    with tempfile.TemporaryDirectory(prefix="physiopose-download-") as tmp:
        out = Path(tmp)
        if name.startswith("landmarks.csv"):
            seq = pio.LandmarkSequence(
                time_s=a["time_s"],
                normalized=a["normalized"],
                world=a["world"],
                visibility=a["visibility"],
                fps=m["fps"],
                refined=a["refined"],
                refined_camera=a["refined_camera"],
                width=m["width"],
                height=m["height"],
                source="device page stream",
            )
            pio.write_landmarks(out / "landmarks.csv", seq, width=m["width"], height=m["height"], fps=m["fps"])
        elif name == "refined.trc":
            pio.write_trc(out / name, a["time_s"], a["refined"], LANDMARK_NAMES, units="m", data_rate=m["fps"])
        else:
            cols = {k: a["angles"][:, i] for i, k in enumerate(ANGLE_NAMES)}
            pio.write_mot(out / name, a["time_s"], cols, in_degrees=True)
        return (out / name).read_bytes()
