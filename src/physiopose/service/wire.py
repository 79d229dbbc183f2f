"""The binary frame format of ``/v1/stream``, beside JSON (``docs/SERVICE.md``, "Binary frames").

The server offers it in its ``started`` message (``"binary": {...}``); a client may then send *binary* WebSocket
messages, each a batch of 1 to :data:`MAX_BATCH_FRAMES` frames, and gets the results of a batch back as one binary
message. JSON text messages stay valid throughout (a client may mix both).

All numbers are little-endian; a message is an 8-byte header and then one array after the other, each holding that
field for every frame of the batch (structure of arrays: every array is contiguous and aligned to its item size,
so both ends read them as views, NumPy's ``frombuffer`` or JavaScript's typed arrays, without copying a value)::

    header      magic (4 bytes: b"PPF1" frames, b"PPR1" results), dtype (uint8: 4 = float32, 8 = float64),
                flags (uint8, 0), count (uint16: frames in the batch)
    frames      seq int64[count] (-1: none), timestamp_s float64[count] (NaN: none),
                normalized dtype[count, 33, 2], world dtype[count, 33, 3], visibility dtype[count, 33]
    results     frame int64[count], seq int64[count], timestamp_s float64[count],
                world dtype[count, 33, 3], camera_frame dtype[count, 33, 3], angles dtype[count, 8]
                (``physiopose.ANGLE_NAMES``' order), bone_ratios dtype[count, 8]
                (``physiopose.engine.skeleton.BONE_TYPES``'
                order), cost dtype[count], server_ms dtype[count], iterations int32[count], detected uint8[count],
                swapped uint8[count, 2]

A frame without a person has all its landmarks and visibilities NaN; a frame with one has none NaN. Results use the
dtype of the frames they answer (float32, BlazePose's own precision, halves the message; float64 is exact). Only
NumPy is needed here: the Python client imports this module too.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from physiopose.engine.skeleton import BONE_TYPES

N_LANDMARKS = 33
N_ANGLES = 8
N_RATIOS = len(BONE_TYPES)
FRAME_MAGIC = b"PPF1"
RESULT_MAGIC = b"PPR1"
HEADER = struct.Struct("<4sBBH")
DTYPES: dict[int, np.dtype] = {4: np.dtype("<f4"), 8: np.dtype("<f8")}
"""The header's dtype byte -> the float type of the message's arrays."""
DTYPE_NAMES = {4: "float32", 8: "float64"}
MAX_BATCH_FRAMES = 32
"""Most frames one binary message may carry (about a second of video at 30 frames/s)."""
NO_SEQ = -1
"""``seq`` of a frame sent without one."""

CLOSE_UNSUPPORTED = 1003
CLOSE_INVALID_PAYLOAD = 1007


def frames_size(count: int, itemsize: int) -> int:
    """Bytes of a frames message of ``count`` frames of ``itemsize``-byte floats."""
    return HEADER.size + count * (16 + itemsize * N_LANDMARKS * 6)


def results_size(count: int, itemsize: int) -> int:
    """Bytes of a results message of ``count`` frames of ``itemsize``-byte floats."""
    return HEADER.size + count * (24 + itemsize * (N_LANDMARKS * 6 + N_ANGLES + N_RATIOS + 2) + 4 + 1 + 2)


def max_batch_frames(max_message_bytes: int) -> int:
    """Most frames a message may carry under the server's message limit (float64 frames fit), at most
    :data:`MAX_BATCH_FRAMES`."""
    fits = (max_message_bytes - HEADER.size) // (16 + 8 * N_LANDMARKS * 6)
    return max(1, min(MAX_BATCH_FRAMES, fits))


def offer(max_message_bytes: int) -> dict[str, object]:
    """What the ``started`` message says about the binary format."""
    return {
        "version": 1,
        "frames_magic": FRAME_MAGIC.decode(),
        "results_magic": RESULT_MAGIC.decode(),
        "dtypes": list(DTYPE_NAMES.values()),
        "max_batch_frames": max_batch_frames(max_message_bytes),
    }


class WireError(ValueError):
    """A binary message that is not a frames message of this format: the stream is closed with ``close_code``."""

    def __init__(self, close_code: int, code: str, message: str):
        super().__init__(message)
        self.close_code = close_code
        self.code = code


@dataclass(frozen=True)
class FrameBatch:
    """The arrays of a decoded frames message (views of one writable buffer), ``count`` frames long."""

    seq: np.ndarray  # (k,) int64, NO_SEQ for none
    timestamp_s: np.ndarray  # (k,) float64, NaN for none
    normalized: np.ndarray  # (k, 33, 2)
    world: np.ndarray  # (k, 33, 3)
    visibility: np.ndarray  # (k, 33)

    @property
    def count(self) -> int:
        return int(self.seq.shape[0])

    @property
    def itemsize(self) -> int:
        return int(self.world.dtype.itemsize)


def _header(data: bytes | bytearray | memoryview, magic: bytes, max_frames: int) -> tuple[np.dtype, int]:
    if len(data) < HEADER.size:
        raise WireError(
            CLOSE_INVALID_PAYLOAD, "invalid_binary", f"binary message of {len(data)} bytes: shorter than its header"
        )
    got, dtype_code, flags, count = HEADER.unpack_from(data)
    if got != magic:
        raise WireError(
            CLOSE_UNSUPPORTED,
            "unsupported_binary",
            f"binary message starts with {bytes(got)!r}, not {magic!r} (version 1 of the frame format)",
        )
    dtype = DTYPES.get(dtype_code)
    if dtype is None:
        raise WireError(
            CLOSE_UNSUPPORTED,
            "unsupported_dtype",
            f"dtype code {dtype_code} is not one of {', '.join(f'{k} ({v})' for k, v in DTYPE_NAMES.items())}",
        )
    if flags != 0:
        raise WireError(CLOSE_INVALID_PAYLOAD, "invalid_binary", f"header flags must be 0, got {flags}")
    if not 1 <= count <= max_frames:
        raise WireError(
            CLOSE_INVALID_PAYLOAD, "invalid_binary", f"a batch holds 1 to {max_frames} frames, this one says {count}"
        )
    return dtype, count


def decode_frames(data: bytes | bytearray, max_frames: int = MAX_BATCH_FRAMES) -> FrameBatch:
    """The arrays of a frames message; raises :class:`WireError` for a header or size that is not the format's.

    The values are not checked here (:mod:`physiopose.service.framecheck` does, compiled, for the whole batch)."""
    dtype, count = _header(data, FRAME_MAGIC, max_frames)
    expected = frames_size(count, dtype.itemsize)
    if len(data) != expected:
        raise WireError(
            CLOSE_INVALID_PAYLOAD,
            "invalid_binary",
            f"binary message of {len(data)} bytes: a batch of {count} {DTYPE_NAMES[dtype.itemsize]} frames is "
            f"{expected} bytes",
        )
    buf = bytearray(data)  # one copy: writable arrays, the same NumPy (and compiled) types as JSON's frames
    off = HEADER.size
    seq = np.frombuffer(buf, "<i8", count, off)
    off += 8 * count
    ts = np.frombuffer(buf, "<f8", count, off)
    off += 8 * count
    n = np.frombuffer(buf, dtype, count * N_LANDMARKS * 2, off).reshape(count, N_LANDMARKS, 2)
    off += n.nbytes
    w = np.frombuffer(buf, dtype, count * N_LANDMARKS * 3, off).reshape(count, N_LANDMARKS, 3)
    off += w.nbytes
    v = np.frombuffer(buf, dtype, count * N_LANDMARKS, off).reshape(count, N_LANDMARKS)
    return FrameBatch(seq, ts, n, w, v)


def encode_frames(
    normalized: np.ndarray,
    world: np.ndarray,
    visibility: np.ndarray,
    seq: np.ndarray | None = None,
    timestamp_s: np.ndarray | None = None,
    dtype: str | np.dtype = "float32",
) -> bytes:
    """A frames message of ``(k, 33, 2|3)``, ``(k, 33, 3)``, ``(k, 33)`` landmarks (NaN = no person; a third
    normalized coordinate is dropped); ``seq`` (k,) integers (-1: none), ``timestamp_s`` (k,) seconds (NaN: none)."""
    dt = np.dtype(dtype).newbyteorder("<")
    if dt.itemsize not in DTYPES or dt.kind != "f":
        raise ValueError(f"dtype must be float32 or float64, not {dt}")
    n = np.asarray(normalized)
    w = np.asarray(world)
    v = np.asarray(visibility)
    k = n.shape[0]
    if n.ndim != 3 or n.shape[1] != N_LANDMARKS or n.shape[2] not in (2, 3):
        raise ValueError(f"normalized must have shape (k, 33, 2|3), got {n.shape}")
    if w.shape != (k, N_LANDMARKS, 3) or v.shape != (k, N_LANDMARKS):
        raise ValueError(f"world must be ({k}, 33, 3) and visibility ({k}, 33); got {w.shape} and {v.shape}")
    if not 1 <= k <= 0xFFFF:
        raise ValueError(f"a batch holds at least one frame (and at most 65535), got {k}")
    s = np.full(k, NO_SEQ, "<i8") if seq is None else np.asarray(seq, "<i8").reshape(k)
    t = np.full(k, np.nan, "<f8") if timestamp_s is None else np.asarray(timestamp_s, "<f8").reshape(k)
    parts = (
        HEADER.pack(FRAME_MAGIC, dt.itemsize, 0, k),
        s.tobytes(),
        t.tobytes(),
        np.ascontiguousarray(n[:, :, :2], dt).tobytes(),
        np.ascontiguousarray(w, dt).tobytes(),
        np.ascontiguousarray(v, dt).tobytes(),
    )
    return b"".join(parts)


class ResultWriter:
    """The results of one binary batch, filled frame by frame on the server and sent as one message.

    :meth:`take` and :meth:`give_back` keep the writers of finished batches for the next ones (a worker needs as many
    as it has batches in progress at once, usually one): its 12 arrays are not allocated for every message."""

    _free: ClassVar[dict[int, list[ResultWriter]]] = {}
    MAX_FREE = 8

    @classmethod
    def take(cls, itemsize: int) -> ResultWriter:
        """An empty writer for up to :data:`MAX_BATCH_FRAMES` results of ``itemsize``-byte floats."""
        free = cls._free.get(itemsize)
        if free:
            w = free.pop()
            w.count = 0
            return w
        return cls(MAX_BATCH_FRAMES, itemsize)

    def give_back(self) -> None:
        free = self._free.setdefault(self.itemsize, [])
        if len(free) < self.MAX_FREE and self.frame.shape[0] == MAX_BATCH_FRAMES:
            free.append(self)

    def __init__(self, capacity: int, itemsize: int):
        dt = DTYPES[itemsize]
        self.itemsize = itemsize
        self.count = 0
        self.frame = np.empty(capacity, "<i8")
        self.seq = np.empty(capacity, "<i8")
        self.timestamp_s = np.empty(capacity, "<f8")
        self.world = np.empty((capacity, N_LANDMARKS, 3), dt)
        self.camera_frame = np.empty((capacity, N_LANDMARKS, 3), dt)
        self.angles = np.empty((capacity, N_ANGLES), dt)
        self.bone_ratios = np.empty((capacity, N_RATIOS), dt)
        self.cost = np.empty(capacity, dt)
        self.server_ms = np.empty(capacity, dt)
        self.iterations = np.empty(capacity, "<i4")
        self.detected = np.empty(capacity, "u1")
        self.swapped = np.empty((capacity, 2), "u1")

    def tobytes(self) -> bytes:
        k = self.count
        return b"".join(
            (
                HEADER.pack(RESULT_MAGIC, self.itemsize, 0, k),
                self.frame[:k].tobytes(),
                self.seq[:k].tobytes(),
                self.timestamp_s[:k].tobytes(),
                self.world[:k].tobytes(),
                self.camera_frame[:k].tobytes(),
                self.angles[:k].tobytes(),
                self.bone_ratios[:k].tobytes(),
                self.cost[:k].tobytes(),
                self.server_ms[:k].tobytes(),
                self.iterations[:k].tobytes(),
                self.detected[:k].tobytes(),
                self.swapped[:k].tobytes(),
            )
        )


RESULT_FIELDS: tuple[tuple[str, str | None, tuple[int, ...]], ...] = (
    ("frame", "<i8", ()),
    ("seq", "<i8", ()),
    ("timestamp_s", "<f8", ()),
    ("world", None, (N_LANDMARKS, 3)),
    ("camera_frame", None, (N_LANDMARKS, 3)),
    ("angles", None, (N_ANGLES,)),
    ("bone_ratios", None, (N_RATIOS,)),
    ("cost", None, ()),
    ("server_ms", None, ()),
    ("iterations", "<i4", ()),
    ("detected", "u1", ()),
    ("swapped", "u1", (2,)),
)
"""The arrays of a results message in order: name, dtype (None: the message's float type), shape per frame."""


def decode_results(data: bytes | bytearray | memoryview) -> dict[str, np.ndarray]:
    """The arrays of a results message (views of ``data``), by :data:`RESULT_FIELDS`' names."""
    dtype, count = _header(data, RESULT_MAGIC, 0xFFFF)
    expected = results_size(count, dtype.itemsize)
    if len(data) != expected:
        raise WireError(
            CLOSE_INVALID_PAYLOAD,
            "invalid_binary",
            f"results message of {len(data)} bytes: {count} {DTYPE_NAMES[dtype.itemsize]} results are {expected}",
        )
    out: dict[str, np.ndarray] = {}
    off = HEADER.size
    for name, dt, shape in RESULT_FIELDS:
        d = np.dtype(dt) if dt is not None else dtype
        size = count * int(np.prod(shape, dtype=int))
        out[name] = np.frombuffer(data, d, size, off).reshape(count, *shape)
        off += size * d.itemsize
    return out
