"""A ``POST /v1/refine`` response written as the refinement produces it, a chunk of frames at a time.

The response (``RefineResponse``, 159 MB for 36,000 frames) is an object of per-field arrays over all frames, but
the refinement yields frames in order. :class:`ResponseSpool` keeps one file per field in the job's private
folder and appends each chunk's values to them; :meth:`ResponseSpool.parts` then gives the response as the
sequence of its pieces, small byte strings (the keys, the brackets, the head and the final bone ratios) and those
files, which the route streams a piece at a time. Neither the job nor the route ever holds the whole response, nor
more than one chunk of the result arrays. The bytes are exactly those of
:func:`physiopose.service.uploads.iter_result` on the whole-sequence result (tests/service/test_job_memory.py).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import orjson

from physiopose.engine.angles import ANGLE_NAMES

Part = bytes | Path
"""A piece of the response: bytes, or a file whose whole content is the piece."""

_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_HEAD_FIELDS = ("time_s", "detected", "world", "camera_frame")
_TAIL_FIELDS = ("ratio_history", "swapped", "cost", "iterations")


def _field_names() -> tuple[str, ...]:
    return (*_HEAD_FIELDS, *(f"angle.{name}" for name in ANGLE_NAMES), *_TAIL_FIELDS)


class ResponseSpool:
    """One file per response field in ``folder``; :meth:`add` appends a chunk of frames to each."""

    def __init__(self, folder: Path):
        self.folder = folder / "response"
        self.folder.mkdir(mode=0o700)
        self._files: dict[str, BinaryIO] = {}
        self._started: set[str] = set()
        try:
            for name in _field_names():
                self._files[name] = open(self.folder / name, "wb")  # noqa: SIM115 - closed by finish/close
        except BaseException:
            self.close()
            raise

    def _append(self, name: str, arr: np.ndarray) -> None:
        if arr.shape[0] == 0:
            return
        body = orjson.dumps(np.ascontiguousarray(arr), option=_NUMPY)[1:-1]  # the elements, NaN/Inf as null
        fh = self._files[name]
        if name in self._started:
            fh.write(b",")
        self._started.add(name)
        fh.write(body)

    def add(self, chunk: dict[str, Any]) -> None:
        """Append one chunk: ``time_s`` (n,), ``detected`` (n,), ``world``/``camera_frame`` (n, 33, 3), ``angles``
        {name: (n,)}, ``ratio_history`` (n, 8), ``swapped`` (n, 2), ``cost`` (n,), ``iterations`` (n,)."""
        self._append("time_s", np.asarray(chunk["time_s"], dtype=float))
        self._append("detected", np.asarray(chunk["detected"], dtype=bool))
        self._append("world", np.asarray(chunk["world"], dtype=float))
        self._append("camera_frame", np.asarray(chunk["camera_frame"], dtype=float))
        for name in ANGLE_NAMES:
            self._append(f"angle.{name}", np.asarray(chunk["angles"][name], dtype=float))
        self._append("ratio_history", np.asarray(chunk["ratio_history"], dtype=float))
        self._append("swapped", np.asarray(chunk["swapped"], dtype=bool))
        self._append("cost", np.asarray(chunk["cost"], dtype=float))
        self._append("iterations", np.asarray(chunk["iterations"], dtype=np.int64))

    def close(self) -> None:
        for fh in self._files.values():
            fh.close()

    def parts(self, head: dict[str, Any], bone_ratios: dict[str, Any]) -> list[Part]:
        """Close the files; the response's pieces in order, all but its closing ``"participant_id"`` and
        ``"stored"`` (the caller appends them). ``head``: ``n_frames``, ``fps``, ``camera``."""
        self.close()
        out: list[Part] = [orjson.dumps(head)[:-1]]

        def array(key: str, name: str) -> Iterator[Part]:
            yield b',"' + key.encode() + b'":['
            yield self.folder / name
            yield b"]"

        for name in _HEAD_FIELDS:
            out.extend(array(name, name))
        out.append(b',"angles":{')
        for i, name in enumerate(ANGLE_NAMES):
            out.append((b"," if i else b"") + orjson.dumps(name) + b":[")
            out.extend([self.folder / f"angle.{name}", b"]"])
        out.append(b'},"bone_ratios":' + orjson.dumps(bone_ratios))
        for name in _TAIL_FIELDS:
            out.extend(array(name, name))
        return out

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)


def parts_size(parts: list[Part]) -> int:
    """Bytes of the response these pieces make."""
    return sum(p.stat().st_size if isinstance(p, Path) else len(p) for p in parts)


def join_parts(parts: list[Part]) -> bytes:
    """The whole response at once (tests and small answers only)."""
    return b"".join(p.read_bytes() if isinstance(p, Path) else p for p in parts)
