"""The computing part of a ``POST /v1/refine`` job: parse, check, refine, encode.

The job refines with one :class:`physiopose.Refiner` a chunk of frames at a time (:func:`refine_in_chunks`) and
appends each chunk's result to the response's files (:mod:`physiopose.service.response`): its memory is the parsed
input and one chunk, not the whole result and its 159 MB of JSON (36,000 frames). What it may take is priced
before it starts (:mod:`physiopose.service.budget`).

Small uploads are computed in the worker's refine thread (:func:`compute`). Uploads of ``refine_in_child_bytes``
and more run in a child process, ``python -m physiopose.service.job SPEC OUTDIR`` (:func:`run_in_child`): in the
worker, ``json.loads`` and pandas hold Python's interpreter lock for up to seconds per call on a large file, and
every frame of a long refinement takes it again, so the worker's streams would wait on it; worse, a batch thread of
lower CPU priority that is preempted while it holds the lock makes the streams wait for the CPU it does not get
(priority inversion). A child shares no interpreter lock with the worker, runs at the refine thread's lower
priority (it inherits it), and returns all its memory when it exits. The database stays with the worker: the
child gets the starting state in its spec and hands back the learnt one.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import HTTPException
from pydantic import ValidationError

from physiopose.engine.config import RefinementConfig
from physiopose.service.models import CameraSpec, format_validation_error
from physiopose.service.response import Part, ResponseSpool

_WORLD_LIMIT_M = 5.0  # the WebSocket frame limits (physiopose.service.models), applied to uploads too
_NORMALIZED_LIMIT = 10.0


def _yield_gil() -> None:
    """Called after every frame (~0.5 ms): hand the interpreter to the event loop if it waits.

    Without it a job in the worker's refine thread keeps the GIL for the whole switch interval (5 ms) each time,
    and a stream's frame, which needs the GIL several times, waits that long at each step.
    """
    time.sleep(0)


def _read_upload(path: Path, suffix: str, max_frames: int) -> Any:
    """Parse an uploaded landmark file with physiopose.io's readers (the same ones the CLI uses)."""
    from physiopose import io

    try:
        return io.read_landmarks(path, max_frames=max_frames)
    except io.LandmarkLimitError as exc:
        raise HTTPException(413, str(exc).replace(str(path), "upload")) from None
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, RecursionError) as exc:
        raise HTTPException(422, str(exc).replace(str(path), "upload")) from None
    except Exception as exc:  # noqa: BLE001 - pyarrow/pandas parser errors of a corrupt file
        raise HTTPException(
            422, f"cannot read the upload as {suffix[1:]}: {str(exc).replace(str(path), 'upload')}"
        ) from None


def _check_ranges(seq: Any) -> None:
    """The WebSocket's limits for uploads too: |world| <= 5 m, |normalized| <= 10, visibility in [0, 1]."""
    for name, arr, limit, unit in (
        ("world", seq.world, _WORLD_LIMIT_M, " m"),
        ("normalized", seq.normalized, _NORMALIZED_LIMIT, ""),
    ):
        with np.errstate(invalid="ignore"):
            bad = np.abs(arr) > limit
        if bad.any():
            t, i, k = (int(v) for v in np.argwhere(bad)[0])
            raise HTTPException(
                422, f"frame {t} landmark {i}: {name} coordinate {arr[t, i, k]:g} outside ±{limit:g}{unit}"
            )


def _resolve_camera(spec: CameraSpec | None, query: dict[str, Any], seq: Any) -> Any:
    if spec is not None:
        return spec.to_camera()
    if query or (seq.width and seq.height):
        merged = dict(query)
        merged.setdefault("width", seq.width)
        merged.setdefault("height", seq.height)
        if merged.get("width") is None or merged.get("height") is None:
            raise HTTPException(422, "camera: give width and height (the file does not record the image size)")
        try:
            return CameraSpec(**merged).to_camera()
        except (ValidationError, ValueError) as exc:
            msg = format_validation_error(exc) if isinstance(exc, ValidationError) else str(exc)
            raise HTTPException(422, f"camera: {msg}") from None
    return None


CHUNK_FRAMES = 1024
"""Frames refined, encoded and appended to the response files at a time in a child (a chunk's result arrays:
~1.8 MB; its encoding ~4.5 MB)."""
WORKER_CHUNK_FRAMES = 256
"""The same in the worker's refine thread: one orjson call holds the interpreter lock the streams need."""
_YIELD_FRAMES = 32
"""In the worker's refine thread, frames refined between two hand-overs of the interpreter (``_yield_gil``)."""


def _release_reader_memory() -> None:
    """Give back the memory pool Arrow kept from reading a Parquet upload (~170 MB at 36,000 frames) before the
    refinement, which runs for minutes, instead of holding it until the process ends."""
    if "pyarrow" in sys.modules:
        import pyarrow

        pyarrow.default_memory_pool().release_unused()


def refine_in_chunks(
    seq: Any,
    fps: float,
    camera: Any,
    state: Any,
    height_m: float | None,
    config: RefinementConfig,
    spool: ResponseSpool,
    chunk_frames: int = CHUNK_FRAMES,
    in_worker: bool = False,
) -> Any:
    """Refine ``seq`` (a :class:`physiopose.io.LandmarkSequence`) with one :class:`physiopose.Refiner`, a chunk of
    frames at a time, appending each chunk's result to ``spool``; returns the camera used and the final state.

    The same frames as :func:`physiopose.refine_sequence` (which also runs a ``Refiner`` over consecutive parts of
    the sequence, :meth:`physiopose.engine.pipeline.Refiner.run`): the engine is causal, so the result does not depend
    on where the parts begin. ValueError as ``refine_sequence`` raises it (a degenerate frame, no person at all).
    """
    from physiopose.engine.angles import body_angles
    from physiopose.engine.camera import Camera, estimate_aspect_ratio
    from physiopose.engine.pipeline import Refiner, check_frame_arrays
    from physiopose.engine.skeleton import BONE_TYPES, N_LANDMARKS

    normalized = np.asarray(seq.normalized, dtype=float)
    world = np.asarray(seq.world, dtype=float)
    visibility = np.asarray(seq.visibility, dtype=float)
    detected = check_frame_arrays(normalized, world, visibility)
    if not detected.any():
        raise ValueError("no frame has a person (every frame is NaN): nothing to refine")
    if camera is None:  # as refine_sequence estimates it: from every detected frame
        aspect = estimate_aspect_ratio(normalized[detected], world[detected])
        camera = Camera.from_fov(1000, max(1, int(round(1000 / aspect))))
    refiner = Refiner(camera, fps, state, height_m, config)
    total = visibility.shape[0]
    if in_worker:
        chunk_frames = min(chunk_frames, WORKER_CHUNK_FRAMES)
    step = _YIELD_FRAMES if in_worker else chunk_frames
    for t0 in range(0, total, chunk_frames):
        t1 = min(t0 + chunk_frames, total)
        n = t1 - t0
        out_world = np.full((n, N_LANDMARKS, 3), np.nan)
        out_cam = np.full((n, N_LANDMARKS, 3), np.nan)
        history = np.empty((n, len(BONE_TYPES)))
        option = np.zeros(n, dtype=np.int64)
        cost = np.full(n, np.nan)
        iterations = np.zeros(n, dtype=np.int64)
        for s0 in range(0, n, step):
            part = slice(s0, min(s0 + step, n))
            src = slice(t0 + part.start, t0 + part.stop)
            outs = (out_world[part], out_cam[part], history[part], option[part], cost[part], iterations[part])
            refiner.run(
                np.ascontiguousarray(normalized[src, :, :2]),
                np.ascontiguousarray(world[src]),
                np.ascontiguousarray(visibility[src]),
                detected[src],
                outs,
            )
            if in_worker:
                _yield_gil()
        spool.add(
            {
                "time_s": seq.time_s[t0:t1],
                "detected": detected[t0:t1],
                "world": out_world,
                "camera_frame": out_cam,
                "angles": body_angles(out_world),
                "ratio_history": history,
                "swapped": np.stack([(option & 1) != 0, (option & 2) != 0], axis=1),
                "cost": cost,
                "iterations": iterations,
            }
        )
        if in_worker:
            _yield_gil()
    return camera, refiner.bone_ratios


def compute(
    path: Path,
    suffix: str,
    spec: dict[str, Any],
    workdir: Path,
    in_worker: bool = False,
    chunk_frames: int = CHUNK_FRAMES,
) -> tuple[list[Part], int, dict[str, Any]]:
    """Parse, check and refine the upload; returns (the response's pieces without its closing part, frames, new
    state). The pieces are small byte strings and files in ``workdir`` written a chunk of frames at a time
    (:mod:`physiopose.service.response`): the result is never in memory whole."""
    import physiopose

    seq = _read_upload(path, suffix, spec["max_frames"])
    _release_reader_memory()
    _check_ranges(seq)
    rate = spec["fps"] or seq.fps
    if rate is None:
        raise HTTPException(422, "frame rate unknown: the file has fewer than two frames and no 'fps'; pass fps")
    camera = _resolve_camera(CameraSpec(**spec["camera"]) if spec["camera"] else None, spec["query_camera"], seq)
    state = physiopose.BoneRatioState.from_dict(spec["state"]) if spec["state"] is not None else None
    config = RefinementConfig(prior=spec.get("prior", "default"))
    spool = ResponseSpool(workdir)
    try:
        camera, learnt = refine_in_chunks(
            seq, float(rate), camera, state, spec["height_m"], config, spool, chunk_frames, in_worker
        )
    except ValueError as exc:
        spool.remove()
        raise HTTPException(422, str(exc)) from None
    except BaseException:
        spool.remove()
        raise
    head = {"n_frames": int(seq.n_frames), "fps": float(rate), "camera": camera.to_dict()}
    ratios = learnt.to_dict()
    return spool.parts(head, ratios), int(seq.n_frames), ratios


def run_in_child(
    path: Path, suffix: str, spec: dict[str, Any], timeout_s: float = 3600.0
) -> tuple[list[Part], int, dict[str, Any]]:
    """:func:`compute` in a child process; returns what it returns (the pieces' files are in ``path``'s folder)."""
    workdir = path.parent
    spec_path = workdir / "job.pickle"
    spec_path.write_bytes(pickle.dumps({"path": str(path), "suffix": suffix, "spec": spec}, protocol=5))
    proc = subprocess.run(
        [sys.executable, "-m", "physiopose.service.job", str(spec_path), str(workdir)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        timeout=timeout_s,
    )
    result_path = workdir / "result.pickle"
    if proc.returncode != 0 or not result_path.exists():
        raise RuntimeError(
            f"refine child exited with {proc.returncode}: {proc.stderr.decode('utf-8', 'replace')[-2000:]}"
        )
    # written by our own child into this upload's private directory
    outcome = pickle.loads(result_path.read_bytes())
    if outcome[0] == "error":
        raise HTTPException(outcome[1], outcome[2])
    if outcome[0] != "ok":
        raise RuntimeError(f"refine child failed: {outcome[1]}")
    return outcome[1], outcome[2], outcome[3]


def main(argv: list[str]) -> int:
    job = pickle.loads(Path(argv[1]).read_bytes())
    workdir = Path(argv[2])
    try:
        parts, n_frames, state = compute(Path(job["path"]), job["suffix"], job["spec"], workdir)
        outcome: tuple = ("ok", parts, n_frames, state)
    except HTTPException as exc:
        outcome = ("error", exc.status_code, str(exc.detail))
    except Exception as exc:  # noqa: BLE001 - a bug: the worker answers 500 and logs this
        import traceback

        outcome = ("crash", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-2000:]}")
    (workdir / "result.pickle").write_bytes(pickle.dumps(outcome, protocol=5))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
