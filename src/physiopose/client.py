"""Python client of the physiopose service (``physiopose serve``; protocol in ``docs/SERVICE.md``).

::

    from physiopose.client import Client
    with Client("http://127.0.0.1:8000", api_key) as c:
        res = c.refine_sequence(normalized, world, visibility, fps=30.0, camera=cam)   # a physiopose.RefinementResult
        for fr in c.stream("walk.parquet", participant_id="p01"):                     # frame by frame
            fr.world, fr.angles, fr.bone_ratios, fr.latency_s
        for fr in c.stream(0, participant_id="p01", fps=30):                          # webcam 0 (BlazePose runs here)
            ...

Only landmarks leave this machine; a webcam's images are processed locally by :mod:`physiopose.capture`.
Streams use the binary frame format when the server offers it (``started["binary"]``; float64 by default, so the
results are exactly ``refine_sequence``'s, with less CPU on both ends than JSON; ``open_stream(..., dtype="float32")``
halves the bytes), JSON otherwise or with ``open_stream(..., binary=False)``;
:meth:`StreamSession.send_batch` sends several frames in one message. Needs ``httpx`` and ``websockets`` (the
``service`` extra).
"""

from __future__ import annotations

import collections
import itertools
import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.bones import BoneRatioState
from physiopose.engine.camera import Camera
from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.engine.pipeline import FrameResult, RefinementResult
from physiopose.engine.skeleton import BONE_TYPES, N_LANDMARKS
from physiopose.io import to_json_list

__all__ = ["Client", "StreamSession", "StreamedFrame", "ServiceError", "InvalidInput", "FrameRejected", "StreamClosed"]

_LANDMARK_SUFFIXES = (".json", ".parquet", ".pq", ".csv")


class ServiceError(RuntimeError):
    """The service refused a request. ``status`` is the HTTP status (or WebSocket close code), ``code`` a name."""

    def __init__(self, message: str, status: int | None = None, code: str | None = None):
        super().__init__(message)
        self.status = status
        self.code = code


class InvalidInput(ServiceError, ValueError):
    """The input was rejected as malformed (HTTP 422): a ValueError, as the local engine would raise."""


class FrameRejected(ServiceError):
    """A frame message was rejected; the stream continues. ``seq`` is the frame's sequence number."""

    def __init__(self, message: str, code: str, seq: int | None):
        super().__init__(message, None, code)
        self.seq = seq


class StreamClosed(ServiceError):
    """The server closed the stream (``status`` = WebSocket close code)."""


@dataclass
class StreamedFrame(FrameResult):
    """A refined frame from the service: :class:`physiopose.FrameResult` plus where and when."""

    index: int = 0
    """Frame number in the session (0, 1, ...)."""
    seq: int | None = None
    time_s: float | None = None
    latency_s: float = float("nan")
    """Round trip from sending the frame to receiving its result."""
    server_ms: float = float("nan")


def _camera_spec(camera: Camera | dict | None) -> dict | None:
    if camera is None:
        return None
    if isinstance(camera, Camera):
        return {k: (int(v) if k in ("width", "height") else float(v)) for k, v in camera.to_dict().items()}
    if isinstance(camera, dict):
        return dict(camera)
    raise TypeError(f"camera must be a physiopose.Camera, a dict or None, not {type(camera).__name__}")


def _state_dict(bone_ratios: BoneRatioState | dict | None) -> dict | None:
    if bone_ratios is None:
        return None
    if isinstance(bone_ratios, BoneRatioState):
        return bone_ratios.to_dict()
    if isinstance(bone_ratios, dict):
        return BoneRatioState.from_dict(bone_ratios).to_dict()
    raise TypeError("bone_ratios must be a BoneRatioState, its to_dict() form or None")


def _refine_options(
    fps: float | None,
    camera: Camera | None,
    bone_ratios: BoneRatioState | dict | None,
    height_m: float | None,
    participant_id: str | None,
    store: bool,
) -> dict[str, Any]:
    """The ``options`` of ``POST /v1/refine`` (unset ones left out: the server's defaults apply)."""
    options: dict[str, Any] = {"store": bool(store)}
    for k, v in (
        ("fps", None if fps is None else float(fps)),
        ("camera", _camera_spec(camera)),
        ("bone_ratios", _state_dict(bone_ratios)),
        ("height_m", None if height_m is None else float(height_m)),
        ("participant_id", participant_id),
    ):
        if v is not None:
            options[k] = v
    return options


def _arr(value: Any, dtype: Any = float) -> np.ndarray:
    return np.array(value, dtype=dtype)


def result_from_json(d: dict[str, Any]) -> RefinementResult:
    """A :class:`physiopose.RefinementResult` from ``POST /v1/refine``'s JSON (null becomes NaN)."""
    t = int(d["n_frames"])
    return RefinementResult(
        world=_arr(d["world"]).reshape(t, N_LANDMARKS, 3),
        camera_frame=_arr(d["camera_frame"]).reshape(t, N_LANDMARKS, 3),
        angles={k: _arr(d["angles"][k]).reshape(t) for k in ANGLE_NAMES if k in d["angles"]},
        bone_ratios=BoneRatioState.from_dict(d["bone_ratios"]),
        ratio_history=_arr(d["ratio_history"]).reshape(t, len(BONE_TYPES)),
        detected=_arr(d["detected"], bool).reshape(t),
        swapped=_arr(d["swapped"], bool).reshape(t, 2),
        cost=_arr(d["cost"]).reshape(t),
        iterations=_arr(d["iterations"], np.int64).reshape(t),
        fps=float(d["fps"]),
        camera=Camera.from_dict(d["camera"]),
        config=DEFAULT_CONFIG,
    )


def _frame_from_json(d: dict[str, Any], latency_s: float) -> StreamedFrame:
    nan = np.full((N_LANDMARKS, 3), np.nan)
    return StreamedFrame(
        world=_arr(d["world"]) if d.get("world") is not None else nan,
        camera_frame=_arr(d["camera_frame"]) if d.get("camera_frame") is not None else nan.copy(),
        angles={k: (float(v) if v is not None else math.nan) for k, v in (d.get("angles") or {}).items()},
        bone_ratios=np.array([d["bone_ratios"][t] for t in BONE_TYPES], dtype=float),
        detected=bool(d["detected"]),
        swapped=(bool(d["swapped"][0]), bool(d["swapped"][1])),
        cost=float(d["cost"]) if d.get("cost") is not None else math.nan,
        iterations=int(d.get("iterations", 0)),
        index=int(d["frame"]),
        seq=d.get("seq"),
        time_s=d.get("timestamp_s"),
        latency_s=latency_s,
        server_ms=float(d.get("server_ms", math.nan)),
    )


def _recv_message(ws: Any, timeout: float | None) -> dict[str, Any] | bytes:
    """The next server message: a JSON message as a dict, a binary (results) message as bytes."""
    from websockets.exceptions import ConnectionClosed

    try:
        data = ws.recv(timeout=timeout)
    except ConnectionClosed as exc:
        rcvd = exc.rcvd
        raise StreamClosed(
            f"stream closed by the server: {rcvd.code if rcvd else 'no close frame'} "
            f"{rcvd.reason if rcvd else ''}".strip(),
            rcvd.code if rcvd else None,
        ) from None
    return data if isinstance(data, bytes) else json.loads(data)


def _recv_json(ws: Any, timeout: float | None) -> dict[str, Any]:
    d = _recv_message(ws, timeout)
    if isinstance(d, bytes):
        raise ServiceError(f"unexpected binary message of {len(d)} bytes before the session started")
    return d


def _frames_from_results(data: bytes, now: float, sent: dict[int, float]) -> list[StreamedFrame]:
    """The refined frames of a binary results message (:mod:`physiopose.service.wire`)."""
    from physiopose.service import wire

    r = wire.decode_results(data)
    out = []
    for k in range(r["frame"].shape[0]):
        seq = int(r["seq"][k])
        t_sent = sent.pop(seq, None) if seq != wire.NO_SEQ else None
        ts = float(r["timestamp_s"][k])
        out.append(
            StreamedFrame(
                world=r["world"][k].astype(float),
                camera_frame=r["camera_frame"][k].astype(float),
                angles=dict(zip(ANGLE_NAMES, r["angles"][k].astype(float).tolist(), strict=True)),
                bone_ratios=r["bone_ratios"][k].astype(float),
                detected=bool(r["detected"][k]),
                swapped=(bool(r["swapped"][k, 0]), bool(r["swapped"][k, 1])),
                cost=float(r["cost"][k]),
                iterations=int(r["iterations"][k]),
                index=int(r["frame"][k]),
                seq=None if seq == wire.NO_SEQ else seq,
                time_s=None if math.isnan(ts) else ts,
                latency_s=now - t_sent if t_sent is not None else math.nan,
                server_ms=float(r["server_ms"][k]),
            )
        )
    return out


class StreamSession:
    """One open ``/v1/stream`` session (from :meth:`Client.open_stream`). Not thread-safe.

    ``step()`` sends a frame and waits for its result; ``send()``/``recv()`` let several frames be in flight, and
    ``send_batch()`` sends several in one message (binary format only; with JSON, one message each).
    """

    def __init__(self, ws: Any, started: dict[str, Any], binary: bool | None = None, dtype: str = "float64"):
        self._ws = ws
        self.started = started
        self.session_id: str = started["session_id"]
        self.participant_id: str | None = started.get("participant_id")
        self.resumed: bool = bool(started.get("resumed"))
        self.initial_bone_ratios = BoneRatioState.from_dict(started["bone_ratios"])
        self.limits: dict[str, Any] = started.get("limits", {})
        self.fps: float = float(started["fps"])
        self._seq = 0
        self._sent: dict[int, float] = {}
        self._last_ts: float | None = None
        self.ended: dict[str, Any] | None = None
        self.closed = False
        offer = started.get("binary")
        if binary and not offer:
            raise ServiceError("the server does not offer the binary frame format (an older server?)")
        self.binary: bool = bool(offer) and binary is not False
        """Frames go out in the binary format (offered by the server, not declined)."""
        self.dtype = dtype
        self.max_batch_frames: int = int(offer.get("max_batch_frames", 1)) if offer else 1
        self._ready: collections.deque[StreamedFrame] = collections.deque()  # decoded, not yet returned

    # --- low level --------------------------------------------------------------------------------------------
    def recv_raw(self, timeout: float | None = 30.0) -> dict[str, Any]:
        """The next server JSON message as a dict (results of binary frames that arrive meanwhile are kept for
        :meth:`recv`); raises :class:`StreamClosed` when the server has closed."""
        while True:
            d = self._recv_any(timeout)
            if not isinstance(d, bytes):
                return d
            self._ready.extend(_frames_from_results(d, time.perf_counter(), self._sent))

    def _recv_any(self, timeout: float | None) -> dict[str, Any] | bytes:
        try:
            return _recv_message(self._ws, timeout)
        except StreamClosed:
            self.closed = True
            raise

    def _timestamp(self, timestamp_s: float | None) -> float | None:
        """``timestamp_s`` if it may be sent (finite and increasing: the server rejects others), else None."""
        if (
            timestamp_s is not None
            and math.isfinite(timestamp_s)
            and (self._last_ts is None or timestamp_s > self._last_ts)
        ):
            self._last_ts = float(timestamp_s)
            return self._last_ts
        return None

    @staticmethod
    def _person(
        normalized: np.ndarray | None, world: np.ndarray | None, visibility: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if normalized is None or world is None or visibility is None:
            return None
        n = np.asarray(normalized, dtype=float)
        w = np.asarray(world, dtype=float)
        v = np.asarray(visibility, dtype=float)
        if np.isnan(n[..., :2]).all() and np.isnan(w).all():
            return None
        return n[:, :2], w, v

    def send(
        self,
        normalized: np.ndarray | None,
        world: np.ndarray | None = None,
        visibility: np.ndarray | None = None,
        timestamp_s: float | None = None,
    ) -> int:
        """Send one frame (None or NaN arrays = no person); returns its sequence number."""
        if self.binary:
            return self.send_batch([(normalized, world, visibility, timestamp_s)])[0]
        seq = self._seq
        self._seq += 1
        msg: dict[str, Any] = {"type": "frame", "seq": seq}
        ts = self._timestamp(timestamp_s)
        if ts is not None:
            msg["timestamp_s"] = ts
        person = self._person(normalized, world, visibility)
        if person is not None:
            msg["normalized"] = to_json_list(person[0])
            msg["world"] = to_json_list(person[1])
            msg["visibility"] = to_json_list(person[2])
        else:
            msg.update(normalized=None, world=None, visibility=None)
        self._sent[seq] = time.perf_counter()
        self._ws.send(json.dumps(msg))
        return seq

    def send_batch(self, frames: Iterable[tuple[Any, ...]]) -> list[int]:
        """Send frames ``(normalized, world, visibility[, timestamp_s])`` in binary messages of up to
        ``max_batch_frames`` each (one JSON message per frame if the session does not use the binary format);
        returns their sequence numbers. Each is answered (or rejected) as if sent alone."""
        items = list(frames)
        if not self.binary:
            return [self.send(*item) for item in items]
        from physiopose.service import wire

        seqs: list[int] = []
        for start in range(0, len(items), self.max_batch_frames):
            chunk = items[start : start + self.max_batch_frames]
            k = len(chunk)
            n = np.full((k, N_LANDMARKS, 2), np.nan)
            w = np.full((k, N_LANDMARKS, 3), np.nan)
            v = np.full((k, N_LANDMARKS), np.nan)
            ts = np.full(k, np.nan)
            seq = np.arange(self._seq, self._seq + k)
            for i, item in enumerate(chunk):
                person = self._person(*item[:3])
                if person is not None:
                    n[i], w[i], v[i] = person
                t = self._timestamp(item[3] if len(item) > 3 else None)
                if t is not None:
                    ts[i] = t
            self._seq += k
            now = time.perf_counter()
            for s_ in seq.tolist():
                self._sent[s_] = now
            self._ws.send(wire.encode_frames(n, w, v, seq, ts, self.dtype))
            seqs.extend(seq.tolist())
        return seqs

    def recv(self, timeout: float | None = 30.0) -> StreamedFrame:
        """The next frame result; raises :class:`FrameRejected` for a rejected frame (the stream continues)."""
        while True:
            if self._ready:
                return self._ready.popleft()
            d = self._recv_any(timeout)
            if isinstance(d, bytes):
                self._ready.extend(_frames_from_results(d, time.perf_counter(), self._sent))
                continue
            kind = d.get("type")
            if kind == "result":
                t_sent = self._sent.pop(d["seq"], None) if "seq" in d else None
                return _frame_from_json(d, time.perf_counter() - t_sent if t_sent is not None else math.nan)
            if kind == "error":
                if "seq" in d:
                    self._sent.pop(d["seq"], None)
                if d.get("fatal"):
                    try:
                        self.recv_raw(5.0)
                    except StreamClosed as exc:
                        raise StreamClosed(f"{d.get('code')}: {d.get('message')}", exc.status, d.get("code")) from None
                    raise StreamClosed(f"{d.get('code')}: {d.get('message')}", None, d.get("code"))
                raise FrameRejected(f"{d.get('code')}: {d.get('message')}", d.get("code", "error"), d.get("seq"))
            if kind == "ended":
                self.ended = d
                raise StreamClosed("the session has ended", 1000, "ended")

    @property
    def in_flight(self) -> int:
        """Frames sent whose result (or rejection) has not been received (or returned by :meth:`recv`) yet."""
        return len(self._sent) + len(self._ready)

    # --- convenience ------------------------------------------------------------------------------------------
    def step(
        self,
        normalized: np.ndarray | None,
        world: np.ndarray | None = None,
        visibility: np.ndarray | None = None,
        timestamp_s: float | None = None,
    ) -> StreamedFrame:
        """Send a frame and return its result (like :meth:`physiopose.Refiner.step`)."""
        self.send(normalized, world, visibility, timestamp_s)
        return self.recv()

    def end(self, timeout: float = 30.0) -> dict[str, Any]:
        """End the session: the server stores the participant's state and answers ``ended`` (returned)."""
        if self.ended is not None or self.closed:
            return self.ended or {}
        self._ws.send(json.dumps({"type": "end"}))
        while self.ended is None:
            try:
                d = self.recv_raw(timeout)
            except StreamClosed:
                break
            if d.get("type") == "ended":
                self.ended = d
        self.close()
        return self.ended or {}

    @property
    def bone_ratios(self) -> BoneRatioState | None:
        """The final state after :meth:`end`."""
        return BoneRatioState.from_dict(self.ended["bone_ratios"]) if self.ended else None

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self._ws.close()
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> StreamSession:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        if exc_type is None:
            self.end()
        self.close()


class Client:
    """Client of a physiopose service.

    Args:
        url: the service's base URL, e.g. ``http://127.0.0.1:8000``.
        api_key: a key from ``physiopose keys create --tenant NAME``.
        timeout: seconds for HTTP requests (``refine_sequence`` of long recordings takes a while).
    """

    def __init__(self, url: str, api_key: str, *, timeout: float = 600.0):
        import httpx

        self.url = url.rstrip("/")
        self.api_key = api_key
        self.timeout = timeout
        self._http = httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {api_key}"}, timeout=timeout)
        if self.url.startswith("https://"):
            self.ws_url = "wss://" + self.url[len("https://") :] + "/v1/stream"
        elif self.url.startswith("http://"):
            self.ws_url = "ws://" + self.url[len("http://") :] + "/v1/stream"
        else:
            raise ValueError(f"url must start with http:// or https://, got {url!r}")

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- HTTP ---------------------------------------------------------------------------------------------------
    def _check(self, r: Any) -> Any:
        if r.status_code < 400:
            return r
        try:
            detail = r.json().get("detail")
        except ValueError:
            detail = r.text
        if not isinstance(detail, str):
            detail = json.dumps(detail)
        cls = InvalidInput if r.status_code == 422 else ServiceError
        raise cls(f"HTTP {r.status_code}: {detail}", r.status_code)

    def health(self) -> dict[str, Any]:
        return self._check(self._http.get("/healthz")).json()

    def list_participants(self) -> list[str]:
        return self._check(self._http.get("/v1/participants")).json()["participants"]

    def get_participant(self, participant_id: str) -> dict[str, Any] | None:
        """The participant's record (``bone_ratios``, ``frames_total``, ...), or None if unknown to your tenant."""
        r = self._http.get(f"/v1/participants/{participant_id}")
        if r.status_code == 404:
            return None
        return self._check(r).json()

    def get_bone_ratios(self, participant_id: str) -> BoneRatioState | None:
        """The participant's stored bone-ratio state, or None if unknown to your tenant."""
        rec = self.get_participant(participant_id)
        return None if rec is None else BoneRatioState.from_dict(rec["bone_ratios"])

    def put_participant(self, participant_id: str, bone_ratios: BoneRatioState | dict) -> dict[str, Any]:
        return self._check(
            self._http.put(f"/v1/participants/{participant_id}", json={"bone_ratios": _state_dict(bone_ratios)})
        ).json()

    def delete_participant(self, participant_id: str) -> bool:
        r = self._http.delete(f"/v1/participants/{participant_id}")
        if r.status_code == 404:
            return False
        self._check(r)
        return True

    def refine_sequence(
        self,
        normalized: np.ndarray,
        world: np.ndarray,
        visibility: np.ndarray,
        fps: float,
        camera: Camera | None = None,
        bone_ratios: BoneRatioState | dict | None = None,
        height_m: float | None = None,
        config: RefinementConfig = DEFAULT_CONFIG,
        solver: str = "lbfgs",
        *,
        participant_id: str | None = None,
        store: bool = True,
    ) -> RefinementResult:
        """:func:`physiopose.refine_sequence` computed by the service; same arguments, same result type.

        Extra: ``participant_id`` starts from that participant's stored ratios (unless ``bone_ratios`` is given)
        and, with ``store``, stores the final ratios for them. The service uses its own refinement parameters,
        so ``config`` and ``solver`` must be the defaults.
        """
        if config != DEFAULT_CONFIG or solver != "lbfgs":
            raise ValueError("the service refines with the default configuration and solver")
        normalized = np.asarray(normalized, dtype=float)
        world = np.asarray(world, dtype=float)
        visibility = np.asarray(visibility, dtype=float)
        if visibility.ndim != 2 or visibility.shape[1] != N_LANDMARKS:
            raise ValueError(f"visibility must have shape (T, 33), got {visibility.shape}")
        t = visibility.shape[0]
        if normalized.shape[:2] != (t, N_LANDMARKS) or normalized.shape[-1] not in (2, 3) or normalized.ndim != 3:
            raise ValueError(f"normalized landmarks must have shape ({t}, 33, 2|3), got {normalized.shape}")
        if world.shape != (t, N_LANDMARKS, 3):
            raise ValueError(f"world landmarks must have shape ({t}, 33, 3), got {world.shape}")
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        n3 = np.zeros((t, N_LANDMARKS, 3))
        n3[..., : normalized.shape[-1]] = normalized
        if normalized.shape[-1] == 2:
            n3[..., 2] = np.where(np.isnan(normalized[..., 0]), np.nan, 0.0)
        options = _refine_options(float(fps), camera, bone_ratios, height_m, participant_id, store)
        return self._post_refine(_encode_recording(np.arange(t) / float(fps), n3, world, visibility), options)

    def refine_file(
        self,
        path: str | Path,
        *,
        fps: float | None = None,
        camera: Camera | None = None,
        bone_ratios: BoneRatioState | dict | None = None,
        height_m: float | None = None,
        participant_id: str | None = None,
        store: bool = True,
    ) -> RefinementResult:
        """Upload a landmark file (``.json``/``.parquet``/``.csv``, as ``physiopose.io`` writes them) and refine it."""
        p = Path(path)
        if p.suffix.lower() not in _LANDMARK_SUFFIXES:
            raise ValueError(f"{p}: not a landmark file ({', '.join(_LANDMARK_SUFFIXES)})")
        options = _refine_options(fps, camera, bone_ratios, height_m, participant_id, store)
        with open(p, "rb") as fh:
            return self._post_refine((p.name, fh, "application/octet-stream"), options)

    def _post_refine(self, upload: tuple[str, Any, str], options: dict[str, Any]) -> RefinementResult:
        """``POST /v1/refine`` of ``(file name, bytes or file, content type)`` with the ``options`` form field."""
        r = self._http.post(
            "/v1/refine", files={"landmarks": upload}, data={"options": json.dumps(options, allow_nan=False)}
        )
        return result_from_json(self._check(r).json())

    # --- streaming ----------------------------------------------------------------------------------------------
    def open_stream(
        self,
        fps: float = 30.0,
        camera: Camera | dict | None = None,
        participant_id: str | None = None,
        height_m: float | None = None,
        bone_ratios: BoneRatioState | dict | None = None,
        *,
        reset: bool = False,
        store: bool = True,
        open_timeout: float = 30.0,
        binary: bool | None = None,
        dtype: str = "float64",
    ) -> StreamSession:
        """Open a WebSocket session; use :meth:`StreamSession.step` per frame and :meth:`StreamSession.end`.

        ``binary``: None (default) uses the binary frame format if the server offers it, False keeps JSON, True
        requires it (:class:`ServiceError` if not offered). ``dtype``: the binary format's float type, float64
        (exact) or float32 (BlazePose's own precision, half the bytes)."""
        from websockets.sync.client import connect

        # __enter__ marks the connection as managed here (websockets >= 17.1 warns otherwise); closed by the session
        ws = connect(
            self.ws_url,
            additional_headers={"Authorization": f"Bearer {self.api_key}"},
            open_timeout=open_timeout,
            max_size=16 * 1024 * 1024,
            compression=None,
        ).__enter__()
        start: dict[str, Any] = {"type": "start", "fps": float(fps), "reset": reset, "store": store}
        if participant_id is not None:
            start["participant_id"] = participant_id
        if camera is not None:
            start["camera"] = _camera_spec(camera)
        if height_m is not None:
            start["height_m"] = float(height_m)
        if bone_ratios is not None:
            start["bone_ratios"] = _state_dict(bone_ratios)
        ws.send(json.dumps(start))
        while True:
            d = _recv_json(ws, open_timeout)
            if d.get("type") == "started":
                break
            if d.get("type") == "error":
                ws.close()
                cls = InvalidInput if d.get("code") == "invalid_start" else ServiceError
                raise cls(f"{d.get('code')}: {d.get('message')}", None, d.get("code"))
        try:
            return StreamSession(ws, d, binary=binary, dtype=dtype)
        except ServiceError:
            ws.close()
            raise

    def stream(
        self,
        source: Any,
        *,
        fps: float | None = None,
        camera: Camera | dict | None = None,
        participant_id: str | None = None,
        height_m: float | None = None,
        bone_ratios: BoneRatioState | dict | None = None,
        reset: bool = False,
        store: bool = True,
        realtime: bool = False,
        window: int = 8,
        on_error: str = "raise",
        model: str | Path | None = None,
        max_frames: int | None = None,
        hfov_deg: float | None = None,
        binary: bool | None = None,
    ) -> Iterator[StreamedFrame]:
        """Stream frames to the service and yield each refined frame, in order.

        Args:
            source: a landmark file (``.json``/``.parquet``/``.csv``, read with :func:`physiopose.io.read_landmarks`),
                a :class:`physiopose.io.LandmarkSequence`, a camera index (int, e.g. 0 for the webcam) or a video
                file (BlazePose runs locally via :func:`physiopose.capture.iter_landmarks`; needs the ``video``
                extra), or an iterable of ``(normalized, world, visibility[, time_s])`` tuples or
                :class:`physiopose.capture.FrameLandmarks`.
            fps: frame rate; default the file's (or 30 for cameras).
            camera: intrinsics; default the file's / the video's image size with ``hfov_deg`` (65° across the
                long side if None), else estimated by the server from the first frame.
            realtime: send at the recording's pace (cameras are paced by themselves); otherwise as fast as the
                server's per-stream frame-rate limit allows.
            window: frames in flight before waiting for results.
            on_error: ``"raise"`` (default) or ``"skip"`` a frame the server rejects.
            binary: the frame format, as in :meth:`open_stream` (default: binary if the server offers it).
        The session ends (state stored) when the source is exhausted or the generator is closed.
        """
        frames, meta = _frames_from_source(source, model=model, max_frames=max_frames)
        first = next(frames, None)
        if first is None:
            return
        if camera is None and meta.get("width") and meta.get("height"):
            camera = {"width": int(meta["width"]), "height": int(meta["height"])}
            if hfov_deg is not None:
                camera["hfov_deg"] = float(hfov_deg)
        rate = float(fps or meta.get("fps") or 30.0)
        session = self.open_stream(
            rate, camera, participant_id, height_m, bone_ratios, reset=reset, store=store, binary=binary
        )
        pacer = _Pacer(float(session.limits.get("max_frame_rate", rate)) * 0.95, realtime and not meta.get("live"))
        results = _Results(session, skip_rejected=on_error == "skip")
        ok = False
        try:
            for n, w, v, ts in _chain(first, frames):
                while len(results.pending) >= max(1, window):
                    yield from results.receive(None)
                # wait for the send time while collecting results (so their latencies are measured promptly)
                yield from results.receive_until(pacer.send_time(ts))
                pacer.sent()
                results.pending.append(session.send(n, w, v, ts))
                yield from results.receive(0.0)
            while results.pending:
                yield from results.receive(None)
            ok = True
        finally:
            if ok or not session.closed:
                try:
                    session.end()
                except Exception:  # noqa: BLE001
                    session.close()
            close = getattr(frames, "close", None)
            if close is not None:
                close()


class _Pacer:
    """When :meth:`Client.stream` may send its next frame: at the recording's pace (``realtime``: the frames'
    times from the first one) and within the server's per-stream frame-rate limit (a token bucket of ``limit``
    frames/s that starts half full)."""

    def __init__(self, limit: float, realtime: bool):
        self.limit = limit
        self.realtime = realtime
        self.t0 = time.perf_counter()
        self.first_ts: float | None = None
        self.tokens = max(1.0, limit * 0.5)
        self.last = time.perf_counter()

    def _refill(self) -> float:
        now = time.perf_counter()
        self.tokens = min(self.limit, self.tokens + (now - self.last) * self.limit)
        self.last = now
        return now

    def send_time(self, ts: float | None) -> float:
        """The ``time.perf_counter()`` at which the frame of time ``ts`` (None: unknown) may be sent."""
        send_at = time.perf_counter()
        if self.realtime and ts is not None:
            if self.first_ts is None:
                self.first_ts = ts
            send_at = max(send_at, self.t0 + (ts - self.first_ts))
        now = self._refill()
        if self.tokens < 1.0:
            send_at = max(send_at, now + (1.0 - self.tokens) / self.limit)
        return send_at

    def sent(self) -> None:
        """A frame was sent: it takes a token."""
        self._refill()
        self.tokens -= 1.0


class _Results:
    """The results of the frames :meth:`Client.stream` has in flight (``pending``: their sequence numbers)."""

    def __init__(self, session: StreamSession, *, skip_rejected: bool):
        self.session = session
        self.skip_rejected = skip_rejected
        self.pending: collections.deque[int] = collections.deque()

    def _settle(self, seq: int | None) -> None:
        """Frame ``seq`` is answered (an unnumbered rejection settles the oldest pending frame)."""
        if seq is not None and seq in self.pending:
            self.pending.remove(seq)
        elif seq is None and self.pending:
            self.pending.popleft()

    def receive(self, timeout: float | None) -> Iterator[StreamedFrame]:
        """Yield results until none is pending or none arrives within ``timeout`` (None: wait for one)."""
        deadline = None if timeout is None else time.perf_counter() + timeout
        while self.pending:
            wait = None if deadline is None else max(0.0, deadline - time.perf_counter())
            try:
                fr = self.session.recv(timeout=wait)
            except TimeoutError:
                return
            except FrameRejected as exc:
                self._settle(exc.seq if exc.seq in self.pending else None)
                if not self.skip_rejected:
                    raise
                if deadline is None:
                    return
                continue
            if fr.seq is not None:
                self._settle(fr.seq)
            yield fr
            if deadline is None:
                return

    def receive_until(self, send_at: float) -> Iterator[StreamedFrame]:
        """Collect results (or sleep, with none pending) until ``time.perf_counter()`` reaches ``send_at``."""
        while (remaining := send_at - time.perf_counter()) > 0:
            if self.pending:
                yield from self.receive(remaining)
            else:
                time.sleep(remaining)


def _chain(first: Any, rest: Iterator[Any]) -> Iterator[Any]:
    yield first
    yield from rest


def _sequence_frames(seq: Any, max_frames: int | None) -> tuple[Iterator[tuple], dict[str, Any]]:
    n_total = seq.n_frames if max_frames is None else min(seq.n_frames, max_frames)

    def gen() -> Iterator[tuple]:
        for i in range(n_total):
            yield seq.normalized[i], seq.world[i], seq.visibility[i], float(seq.time_s[i])

    return gen(), {"fps": seq.fps, "width": seq.width, "height": seq.height}


def _capture_frames(source: int | str | Path, model: Any, max_frames: int | None) -> tuple[Iterator[tuple], dict]:
    """BlazePose run here on a camera or a video; the image size is taken from the first frame."""
    from physiopose.capture import iter_landmarks

    meta: dict[str, Any] = {"live": isinstance(source, int)}
    it = iter_landmarks(source, model, max_frames=max_frames, return_images=True)

    def gen() -> Iterator[tuple]:
        try:
            for fr in it:
                if fr.image is not None:
                    meta.setdefault("height", int(fr.image.shape[0]))
                    meta.setdefault("width", int(fr.image.shape[1]))
                    fr.image = None  # only the landmarks leave this machine
                yield fr.normalized, fr.world, fr.visibility, float(fr.time_s)
        finally:
            it.close()

    g = gen()
    first = next(g, None)  # runs the first frame, so that meta has the image size
    if first is None:
        return iter(()), meta
    return _chain(first, g), meta


def _item_frame(item: Any) -> tuple:
    """One item of an iterable source as ``(normalized, world, visibility, time_s or None)``."""
    if hasattr(item, "normalized") and hasattr(item, "world"):
        return item.normalized, item.world, item.visibility, getattr(item, "time_s", None)
    item = tuple(item)
    if len(item) == 3:
        return (*item, None)
    if len(item) == 4:
        return item
    raise ValueError("stream items must be (normalized, world, visibility[, time_s]) tuples")


def _frames_from_source(
    source: Any, model: Any = None, max_frames: int | None = None
) -> tuple[Iterator[tuple], dict[str, Any]]:
    """``(iterator of (normalized, world, visibility, time_s), metadata)`` for :meth:`Client.stream`."""
    from physiopose import io as pio

    if isinstance(source, (str, Path)) and Path(source).suffix.lower() in _LANDMARK_SUFFIXES:
        return _sequence_frames(pio.read_landmarks(source), max_frames)
    if isinstance(source, pio.LandmarkSequence):
        return _sequence_frames(source, max_frames)
    if isinstance(source, (int, str, Path)) and not isinstance(source, bool):
        return _capture_frames(source, model, max_frames)
    if not isinstance(source, Iterable):
        raise TypeError(f"cannot stream from {type(source).__name__}")
    items = source if max_frames is None else itertools.islice(source, max_frames)
    return (_item_frame(item) for item in items), {}


def _encode_recording(
    time_s: np.ndarray, normalized: np.ndarray, world: np.ndarray, visibility: np.ndarray
) -> tuple[str, bytes, str]:
    """The recording as a Parquet landmark table (compact, exact floats), or landmark JSON without pyarrow."""
    from physiopose import io as pio

    try:
        import pandas  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError:
        seq = pio.LandmarkSequence(time_s, normalized, world, visibility)
        return "recording.json", pio.encode_landmarks_json(seq).encode("utf-8"), "application/json"
    import tempfile

    with tempfile.TemporaryDirectory(prefix="physiopose-client-") as tmp:
        path = Path(tmp) / "recording.parquet"
        pio.write_landmarks(
            path,
            {"time_s": time_s, pio.SOURCE_NORMALIZED: normalized, pio.SOURCE_WORLD: world, "visibility": visibility},
        )
        return "recording.parquet", path.read_bytes(), "application/vnd.apache.parquet"
