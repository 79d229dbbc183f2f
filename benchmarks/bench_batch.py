"""Wall time of one `physiopose batch` with 1 and with 2 local Dask workers, measured alternately in one sitting.

    .venv/bin/python benchmarks/bench_batch.py [--rounds 2] [--videos 2] [--frames 120]

Before the rounds one small batch fills numba's cache. The batch: ``--videos`` copies of the bundled demo
clip (its first ``--frames`` frames, each in its own folder, so the names collide and are told apart) and the two
recordings of data/landmarks/ (sports2d-demo, pose2sim-single cam01) as landmark files, with every output (overlay
and report included), into a fresh folder each time (nothing skipped). The wall time is the whole command's
(cluster start, worker imports, the inputs, the summary table), as a user sees it; the rounds alternate 1, 2, 1,
2 … workers so that a change of machine load hits both alike. The load average is printed before and after each
batch, the CPU seconds it used (this process and its worker processes), and the seconds the workers spent
compiling numba's code (a batch where it was compiled again, because another process changed a source file
meanwhile, is flagged): the figures mean something only next to them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from physiopose import batch, runner
from physiopose import io as pio

ROOT = Path(__file__).resolve().parents[1]


def _clip(src: Path, path: Path, n: int) -> None:
    import cv2

    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    path.parent.mkdir(parents=True, exist_ok=True)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"mp4v"), fps, size)
    for _ in range(n):
        ok, frame = cap.read()
        if not ok:
            break
        vw.write(frame)
    vw.release()
    cap.release()


def _landmark_file(npz: Path, path: Path) -> int:
    d = np.load(npz)
    seq = pio.LandmarkSequence(
        time_s=d["time_s"],
        normalized=d["normalized"].astype(float),
        world=d["world"].astype(float),
        visibility=d["visibility"].astype(float),
    )
    pio.write_landmarks(path, seq, width=int(d["width"]), height=int(d["height"]), fps=float(d["fps"]))
    return int(d["time_s"].shape[0])


def make_inputs(folder: Path, videos: int, frames: int) -> list[str]:
    for k in range(videos):
        _clip(runner.bundled_demo(), folder / f"session{k + 1}" / "demo.mp4", frames)
    n1 = _landmark_file(ROOT / "data/landmarks/sports2d-demo/demo.npz", folder / "landmarks" / "sports2d-demo.csv")
    n2 = _landmark_file(ROOT / "data/landmarks/pose2sim-single/cam01.npz", folder / "landmarks" / "cam01.parquet")
    print(f"inputs: {videos} videos of {frames} frames (the demo clip), landmark files of {n1} and {n2} frames")
    return [str(folder)]


COMPILE_NOTE_S = 5.0
"""A batch whose workers spent longer than this compiling numba's code is flagged (and left out of the second
median): with a valid cache loading the compiled code takes about a second per worker process."""


def _compile_s(row: dict) -> float:
    try:
        summary = json.loads((Path(row["output"]) / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return 0.0
    return float(summary.get("timings", {}).get("compile_s") or 0.0)


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its finished children (the worker processes, once their
    cluster is closed)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=2, help="rounds of (1 worker, 2 workers)")
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--frames", type=int, default=120, help="frames of each video (the demo has 120)")
    args = ap.parse_args()
    print(f"cores: {len(os.sched_getaffinity(0))}; load average (1/5/15 min) at start: {load()}")
    times: dict[int, list[float]] = {1: [], 2: []}
    recompiled: dict[int, list[int]] = {1: [], 2: []}
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        inputs = make_inputs(Path(tmp) / "in", args.videos, args.frames)
        t0 = time.perf_counter()  # numba's cache filled (and every import warm on disk) before the rounds
        batch.run_batch([str(Path(tmp) / "in" / "landmarks" / "cam01.parquet")], Path(tmp) / "warm", workers=1)
        print(f"warm-up batch (one landmark file, 1 worker): {time.perf_counter() - t0:.1f} s")
        for r in range(args.rounds):
            for workers in (1, 2):
                before = load()
                cpu0 = _cpu_s()
                t0 = time.perf_counter()
                res = batch.run_batch(inputs, Path(tmp) / f"out-{r}-{workers}", workers=workers, progress=False)
                wall = time.perf_counter() - t0
                cpu = _cpu_s() - cpu0
                assert not res.failed, res.failed
                times[workers].append(wall)
                busy = sum(float(row["wall_s"]) for row in res.rows)
                compiled = sum(_compile_s(row) for row in res.rows)
                if compiled > COMPILE_NOTE_S:
                    recompiled[workers].append(r)
                print(
                    f"round {r + 1}, {workers} worker(s): {wall:6.1f} s wall ({len(res.rows)} inputs, "
                    f"{busy:.1f} s in the inputs' tasks, numba compilation {compiled:.1f} s, CPU {cpu:.1f} s); load "
                    f"before {before}, after {load()}"
                )
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    print(f"median wall: 1 worker {m1:.1f} s, 2 workers {m2:.1f} s; speed-up x{m1 / m2:.2f}")
    ratios = [a / b for a, b in zip(times[1], times[2], strict=True)]
    print("per-round speed-up (1-worker / 2-worker wall): " + ", ".join(f"x{x:.2f}" for x in ratios))
    clean = [r for r in range(args.rounds) if r not in recompiled[1] + recompiled[2]]
    if len(clean) < args.rounds:
        again = ", ".join(str(r + 1) for r in range(args.rounds) if r not in clean)
        print(
            f"rounds where a worker compiled numba's code again (> {COMPILE_NOTE_S:.0f} s: its cache was invalid, "
            f"e.g. a source file changed meanwhile): {again}"
        )
    if clean:
        c1, c2 = statistics.median(times[1][r] for r in clean), statistics.median(times[2][r] for r in clean)
        print(f"without those rounds: median wall 1 worker {c1:.1f} s, 2 workers {c2:.1f} s; speed-up x{c1 / c2:.2f}")


if __name__ == "__main__":
    main()
