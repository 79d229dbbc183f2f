"""A bounded record of the frames a stream refined, kept for download after the stream ends.

Only streams opened with ``/v1/stream?record=1`` (the device page does) are recorded: every *refined* frame's
input landmarks, refined landmarks (hip-centred and camera frame) and body angles, up to
:data:`MAX_FRAMES` frames per stream and :data:`MAX_WORKER_FRAMES` frames held in memory by all the recording
streams of a worker process (beyond either, later frames are not recorded and the record says ``truncated``).

When the stream ends (``end``, disconnect, error close, revocation) the record is written to a private spool
folder (mode 0700, files 0600) as ``<session id>.npz``, where every worker process of the host finds it, and is
deleted after :data:`TTL_S` seconds. The download endpoints (:mod:`physiopose.web`) turn it into files with
:mod:`physiopose.io`'s own writers (landmark CSV, TRC, MOT), for the tenant whose key streamed it only.

Two hooks in :mod:`physiopose.service.streams` feed it: :func:`on_frame` after each refined frame and
:func:`on_release` when the stream releases its slot.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.angles import ANGLE_NAMES
from physiopose.skeleton import N_LANDMARKS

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
TTL_S = _env_int("PHYSIOPOSE_RECORD_TTL_S", 3600)
"""Seconds a finished session's record stays downloadable."""
ENV_DIR = "PHYSIOPOSE_RECORD_DIR"
SESSION_ID = re.compile(r"^[0-9a-f]{32}$")
_BYTES_PER_FRAME = 8 * (N_LANDMARKS * (3 + 3 + 1 + 3 + 3) + len(ANGLE_NAMES) + 1)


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
            "range_of_motion_deg": rom,
        }


# --- the worker's live records (touched by the event loop only) -----------------------------------------------
_live: dict[str, SessionRecord] = {}
_declined: set[str] = set()  # streams already found not to ask for a record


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
    rec = SessionRecord(
        session_id=session.stream_id,
        tenant_id=int(session.principal.tenant_id),
        tenant=str(session.principal.tenant),
        fps=float(session.refiner.fps),
        width=int(cam.width) if cam is not None and cam.width else None,
        height=int(cam.height) if cam is not None and cam.height else None,
        participant_id=session.participant_id,
    )
    _live[session.stream_id] = rec
    return rec


def on_frame(session: Any, message: Any, result: dict[str, Any]) -> None:
    """Hook: ``session`` (a ``StreamSession``) refined the ``frame`` ``message`` and answers ``result``."""
    rec = _live.get(session.stream_id)
    if rec is None:
        rec = _open(session)
        if rec is None:
            return
    if rec.truncated:
        return
    if len(rec) >= MAX_FRAMES or _live_frames() >= MAX_WORKER_FRAMES:
        rec.truncated = True
        log.info("session record %s truncated at %d frames", rec.session_id, len(rec))
        return
    rec.add(message, result)


async def on_release(session: Any) -> None:
    """Hook: the stream ends; write its record (if any) to the spool, off the event loop."""
    import anyio

    _declined.discard(session.stream_id)
    rec = _live.pop(session.stream_id, None)
    if rec is None or len(rec) == 0:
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


def write_spool(rec: SessionRecord) -> Path:
    import json

    d = spool_dir()
    purge()
    path = d / f"{rec.session_id}.npz"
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
    path = spool_dir() / f"{session_id}.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError):
        raise RecordError("no such session record") from None
    if meta.get("tenant_id") != tenant_id or time.time() - path.stat().st_mtime > TTL_S:
        raise RecordError("no such session record")  # another tenant's: the same answer as missing
    return FinishedRecord(meta, arrays)


def memory_estimate(frames: int) -> int:
    """Bytes a record of ``frames`` frames holds in memory (float64 arrays)."""
    return frames * _BYTES_PER_FRAME
