"""``POST /v1/refine`` bodies in bounded memory: spooled to disk, sized before parsing, answered in pieces.

* The body goes to a temporary file as it arrives (``max_upload_bytes``, ``body_timeout_s``), so requests waiting
  for a refine slot hold disk, not memory.
* A JSON body is parsed by :mod:`json` into Python objects that can take 20× its size (``[[],[],…]``); before
  parsing, :func:`json_parse_estimate` bounds that from the counts of its structural characters, and a body whose
  estimate exceeds ``max_parse_bytes`` is refused (413). The landmark readers then refuse more frames than
  ``max_refine_frames`` before allocating per-frame arrays (:func:`physiopose.io.read_landmarks`).
* The response (159 MB for 36,000 frames) is encoded with orjson straight from the NumPy arrays of one chunk of
  frames at a time as the refinement produces them, into files of the upload's folder
  (:mod:`physiopose.service.response`), which the route streams: no Python list of floats, no whole response in
  memory, and no single call that holds the interpreter for long while streams on the same event loop wait.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import orjson

_CHUNK = 1 << 20

UPLOAD_PREFIX = "physiopose-upload-"
"""Prefix of an upload's private temporary folder, ``physiopose-upload-<worker pid>-<random>``."""
LEGACY_SPOOL_AGE_S = 2 * 3600.0
"""Folders of releases before issue 22 (``physiopose-upload-<random>``, no pid) are removed once this old: longer
than any job runs (the child's one-hour timeout plus the body's two minutes)."""


def new_upload_dir() -> str:
    """A private (0700) temporary folder for one upload, named after this worker process."""
    import tempfile

    return tempfile.mkdtemp(prefix=f"{UPLOAD_PREFIX}{os.getpid()}-")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process of that pid: not ours, but alive
        return True
    return True


def purge_stale_uploads(folder: str | None = None, now: float | None = None) -> int:
    """Remove the upload folders of worker processes that are gone (a crash or SIGKILL leaves them behind: nothing
    else deletes them); returns how many. Called by every worker when it starts: folders named after a live
    process other than this one are another worker's running jobs and stay; this worker has none yet, so folders
    bearing its own pid (a dead process's, reused) go too."""
    import shutil
    import tempfile

    folder = folder or tempfile.gettempdir()
    now = time.time() if now is None else now
    me = os.getpid()
    removed = 0
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return 0
    for entry in entries:
        if not entry.name.startswith(UPLOAD_PREFIX) or not entry.is_dir(follow_symlinks=False):
            continue
        owner, sep, _rest = entry.name[len(UPLOAD_PREFIX) :].partition("-")
        try:
            if entry.stat(follow_symlinks=False).st_uid != os.getuid():
                continue  # another user's (another service on the host)
            if sep and owner.isdigit():
                stale = int(owner) == me or not _alive(int(owner))
            else:  # a folder of an older release: no owner in its name
                stale = now - entry.stat(follow_symlinks=False).st_mtime > LEGACY_SPOOL_AGE_S
        except OSError:
            continue
        if stale:
            shutil.rmtree(entry.path, ignore_errors=True)
            removed += 1
    return removed


# Upper bounds of what json.loads allocates (CPython 3.11, 64-bit), measured on bodies made of one token kind:
# an empty list or dict (plus its slot in the parent) ~70 B, a float value ~36 B, a short string ~64 B (two quotes
# and a comma), a one-entry dict ~190 B. Keys of objects are shared (json's memo), so real landmark JSON takes
# about half of its estimate (tests/service/test_hardening.py checks both directions).
_BYTES_PER_CONTAINER = 72
_BYTES_PER_VALUE = 40
_BYTES_PER_QUOTE = 16


def json_parse_estimate(path: Path) -> int:
    """An upper estimate of the memory ``json.loads`` of the file takes (bytes), from a pass over its bytes."""
    containers = values = quotes = size = 0
    with open(path, "rb") as fh:
        while True:
            block = fh.read(_CHUNK)
            if not block:
                break
            size += len(block)
            containers += block.count(b"[") + block.count(b"{")
            values += block.count(b",")
            quotes += block.count(b'"')
    # the text itself is held twice while parsing (bytes read + decoded str)
    return 2 * size + _BYTES_PER_CONTAINER * containers + _BYTES_PER_VALUE * (values + 1) + _BYTES_PER_QUOTE * quotes


_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_BLOCK_FRAMES = 256


def _array_chunks(arr: np.ndarray) -> Iterator[bytes]:
    """``arr`` (T, ...) as a JSON array, ``_BLOCK_FRAMES`` frames per piece (NaN/Inf become null)."""
    arr = np.ascontiguousarray(arr)
    if arr.shape[0] == 0:
        yield b"[]"
        return
    for start in range(0, arr.shape[0], _BLOCK_FRAMES):
        piece = orjson.dumps(arr[start : start + _BLOCK_FRAMES], option=_NUMPY)
        yield (b"[" if start == 0 else b",") + piece[1:-1]
        time.sleep(0)  # let the event loop's thread have the interpreter between pieces
    yield b"]"


def iter_result(res: Any, time_s: np.ndarray) -> Iterator[bytes]:
    """``RefineResponse`` JSON of a whole :class:`physiopose.RefinementResult` as byte pieces, all but its last
    fields (``,"participant_id": …, "stored": …}``). The service writes the same bytes a chunk of frames at a time
    (:mod:`physiopose.service.response`); this is their reference (tests/service/test_job_memory.py)."""
    head = {"n_frames": int(res.world.shape[0]), "fps": float(res.fps), "camera": res.camera.to_dict()}
    yield orjson.dumps(head)[:-1]
    fields: list[tuple[str, Any]] = [
        ("time_s", np.asarray(time_s, dtype=float)),
        ("detected", np.asarray(res.detected, dtype=bool)),
        ("world", np.asarray(res.world, dtype=float)),
        ("camera_frame", np.asarray(res.camera_frame, dtype=float)),
    ]
    for name, arr in fields:
        yield b',"' + name.encode() + b'":'
        yield from _array_chunks(arr)
    yield b',"angles":{'
    for i, (name, arr) in enumerate(res.angles.items()):
        yield (b"," if i else b"") + orjson.dumps(name) + b":"
        yield from _array_chunks(np.asarray(arr, dtype=float))
    yield b'},"bone_ratios":' + orjson.dumps(res.bone_ratios.to_dict())
    for name, arr in (
        ("ratio_history", np.asarray(res.ratio_history, dtype=float)),
        ("swapped", np.asarray(res.swapped, dtype=bool)),
        ("cost", np.asarray(res.cost, dtype=float)),
        ("iterations", np.asarray(res.iterations, dtype=np.int64)),
    ):
        yield b',"' + name.encode() + b'":'
        yield from _array_chunks(arr)
