"""Benchmark: frames/s of physiopose.refine_sequence on one core, against plain references, in one run.

Methods, all minimising the same per-frame cost from the same inputs:
* compiled  — the default: numba-compiled cost, analytic gradient and L-BFGS loop;
* scipy     — SciPy's L-BFGS-B driving the compiled cost and analytic gradient;
* scipy-fd  — the plain reference: SciPy's L-BFGS-B with its finite-difference gradient on the NumPy cost.
Also prints the per-frame latency of ``Refiner.step`` (median, p99), the streaming path the service uses. The
compiled rows are given with the posture prior (``--prior``, default the shipped one), with it read once per frame
(``prior_mirror=False``) and without it.
Each method refines the whole recording (warm-started frame to frame, as in use); the finite-difference
reference is run on the first --fd-frames frames only (it is slow), and the compiled solver's figures are also
given on those frames. Speeds are the best of --repeat runs. Mean converged costs are printed per method.

Usage:  python benchmarks/bench_refine.py [--recording data/landmarks/pose2sim-single/cam01.npz] [--prior FILE]
"""

from __future__ import annotations

import argparse
import gc
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import physiopose as pp  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def load(path: Path):
    d = np.load(path)
    camera = pp.Camera.from_fov(int(d["width"]), int(d["height"]))
    ref = ROOT / "data/reference/pose2sim-single/reference.npz"
    if "pose2sim-single" in str(path) and ref.exists():
        camera = pp.Camera.from_matrix(np.load(ref)[f"K_{path.stem}"], int(d["width"]), int(d["height"]))
    return d["normalized"], d["world"], d["visibility"], float(d["fps"]), camera


def timed(solver: str, data, frames: slice, repeat: int, config):
    n, w, v, fps, cam = data
    best = np.inf
    res = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        res = pp.refine_sequence(n[frames], w[frames], v[frames], fps, cam, solver=solver, config=config)
        best = min(best, time.perf_counter() - t0)
    det = res.detected
    return det.sum() / best, float(np.mean(res.cost[det])), float(np.mean(res.iterations[det])), res


def stream_latencies(data, repeat: int, config) -> np.ndarray:
    """Per-frame wall time (ms) of :meth:`physiopose.Refiner.step` over the recording, ``repeat`` times, in steady
    state: after one frame of a first ``Refiner`` (the streaming path's compiled functions, ``frame_step`` and the
    frame check, are loaded from numba's cache at their first call, 0.1-0.5 s, once per process: the service does
    that in its warm-up, before a worker takes connections)."""
    n, w, v, fps, cam = data
    pp.Refiner(cam, fps, config=config).step(n[0], w[0], v[0])
    out = []
    for _ in range(repeat):
        refiner = pp.Refiner(cam, fps, config=config)
        for t in range(n.shape[0]):
            t0 = time.perf_counter()
            refiner.step(n[t], w[t], v[t])
            out.append(time.perf_counter() - t0)
    return np.array(out) * 1e3


class GcPauses:
    """The garbage collector's runs (count, longest) while it is installed (``gc.callbacks``)."""

    def __init__(self) -> None:
        self.count = 0
        self.longest_ms = 0.0
        self._t0 = 0.0
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.count += 1
            self.longest_ms = max(self.longest_ms, (time.perf_counter() - self._t0) * 1e3)

    def stop(self) -> None:
        gc.callbacks.remove(self._callback)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", type=Path, default=ROOT / "data/landmarks/pose2sim-single/cam01.npz")
    ap.add_argument("--fd-frames", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--prior", default="default", help="posture prior: default, none or a .npz file")
    args = ap.parse_args()
    with_prior = pp.RefinementConfig(prior=args.prior)
    no_prior = pp.RefinementConfig(prior="none")
    one_reading = with_prior.with_(prior_mirror=False)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    data = load(args.recording)
    all_frames = slice(None)
    head = slice(0, args.fd_frames)
    for cfg in (with_prior, no_prior, one_reading):  # warm-up: compile (cached on disk afterwards)
        pp.refine_sequence(*data[:3], data[3], data[4], config=cfg)
    n_frames = data[0].shape[0]
    print(
        f"recording {args.recording.relative_to(ROOT) if args.recording.is_relative_to(ROOT) else args.recording}:"
        f" {n_frames} frames at {data[3]:g} fps; one core; best of {args.repeat}"
    )
    print(f"{'method':22s} {'frames':>7s} {'frames/s':>10s} {'mean cost':>12s} {'iterations':>11s}")
    rows = []
    for label, solver, frames, repeat, cfg in (
        ("compiled, no prior", "lbfgs", all_frames, args.repeat, no_prior),
        ("compiled, prior", "lbfgs", all_frames, args.repeat, with_prior),
        ("compiled, prior once", "lbfgs", all_frames, args.repeat, one_reading),
        ("scipy, prior", "scipy", all_frames, max(1, args.repeat // 2), with_prior),
        ("compiled, prior", "lbfgs", head, args.repeat, with_prior),
        ("scipy-fd, prior", "scipy-fd", head, 1, with_prior),
    ):
        fps, cost, its, _ = timed(solver, data, frames, repeat, cfg)
        count = len(range(*frames.indices(n_frames)))
        rows.append((label, count, fps, cost))
        print(f"{label:22s} {count:7d} {fps:10.1f} {cost:12.6f} {its:11.1f}")
    print(f"prior on / off, compiled, whole recording: {rows[1][2] / rows[0][2]:.2f}x the speed")
    print(f"prior read twice (prior_mirror) / once: {rows[1][2] / rows[2][2]:.2f}x the speed")
    del rows[2]
    for label, cfg in (("no prior", no_prior), ("prior", with_prior)):
        pauses = GcPauses()
        step_ms = stream_latencies(data, args.repeat, cfg)
        pauses.stop()
        print(
            f"Refiner.step, {label} (one frame at a time, as the service streams; {step_ms.size} frames, steady "
            f"state): median {np.median(step_ms):.3f} ms, p99 {np.percentile(step_ms, 99):.3f} ms, max "
            f"{step_ms.max():.3f} ms ({int((step_ms > 10).sum())} over 10 ms); garbage collections meanwhile: "
            f"{pauses.count}, longest {pauses.longest_ms:.2f} ms"
        )
    rows = rows[1:]
    print(f"speed-up of compiled over scipy (analytic gradient), whole recording: {rows[0][2] / rows[1][2]:.1f}x")
    print(
        f"speed-up of compiled over the scipy finite-difference reference, first {args.fd_frames} frames: "
        f"{rows[2][2] / rows[3][2]:.0f}x (mean cost {rows[2][3]:.6f} vs {rows[3][3]:.6f})"
    )


if __name__ == "__main__":
    main()
