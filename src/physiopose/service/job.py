"""The computing part of a ``POST /v1/refine`` job: parse, check, refine, encode.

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

from physiopose.config import RefinementConfig
from physiopose.service.models import CameraSpec, format_validation_error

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


def compute(path: Path, suffix: str, spec: dict[str, Any], out: Path | None = None) -> tuple[Any, int, dict[str, Any]]:
    """Parse, check and refine the upload; returns (response pieces without the closing part, frames, new state).

    With ``out``, the pieces are written to that file as they are encoded (a child process; never all in memory)
    and the first element returned is ``out``.
    """
    import physiopose
    from physiopose.service.uploads import encode_result, iter_result

    seq = _read_upload(path, suffix, spec["max_frames"])
    _check_ranges(seq)
    rate = spec["fps"] or seq.fps
    if rate is None:
        raise HTTPException(422, "frame rate unknown: the file has fewer than two frames and no 'fps'; pass fps")
    camera = _resolve_camera(CameraSpec(**spec["camera"]) if spec["camera"] else None, spec["query_camera"], seq)
    state = physiopose.BoneRatioState.from_dict(spec["state"]) if spec["state"] is not None else None
    try:
        res = physiopose.refine_sequence(
            seq.normalized,
            seq.world,
            seq.visibility,
            fps=float(rate),
            camera=camera,
            bone_ratios=state,
            height_m=spec["height_m"],
            config=RefinementConfig(prior=spec.get("prior", "default")),
            progress=_yield_gil,
        )
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    n_frames, learnt, time_s = seq.n_frames, res.bone_ratios.to_dict(), seq.time_s
    del seq  # the parsed upload is not needed for the encoding
    if out is None:
        return encode_result(res, time_s), n_frames, learnt
    with open(out, "wb") as fh:
        for piece in iter_result(res, time_s):
            fh.write(piece)
    return out, n_frames, learnt


def run_in_child(path: Path, suffix: str, spec: dict[str, Any], timeout_s: float = 3600.0) -> tuple[Path, int, dict]:
    """:func:`compute` in a child process; returns (file holding the response pieces, frames, new state)."""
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
    return workdir / "body.json", outcome[1], outcome[2]


def main(argv: list[str]) -> int:
    job = pickle.loads(Path(argv[1]).read_bytes())
    workdir = Path(argv[2])
    try:
        _, n_frames, state = compute(Path(job["path"]), job["suffix"], job["spec"], workdir / "body.json")
        outcome: tuple = ("ok", n_frames, state)
    except HTTPException as exc:
        outcome = ("error", exc.status_code, str(exc.detail))
    except Exception as exc:  # noqa: BLE001 - a bug: the worker answers 500 and logs this
        import traceback

        outcome = ("crash", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()[-2000:]}")
    (workdir / "result.pickle").write_bytes(pickle.dumps(outcome, protocol=5))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
