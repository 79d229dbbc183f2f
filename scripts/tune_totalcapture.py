"""Coordinate search of the refinement's parameters on TotalCapture's *tuning* takes (the revision of 2026-12).

Data: a local copy of the BlazeWild/Blaze2Cap layout (``DIR/blazeposeall``, ``DIR/totalcapture_dataset``), read
with :mod:`physiopose.evaluation.totalcapture`. Only subject S1's tuning takes
(:data:`physiopose.evaluation.core.TOTALCAPTURE_TUNING_SEQUENCES`: acting3, freestyle1) enter the search; the
held-out takes are scored once, with ``--report``, for the configuration given. Subject S2 is never read.

Objective (lower is better), pooled over the tuning frames::

    mean angle error + 2 · Σ_angles max(0, error − BlazePose's error) + 0.02 · p95 angle error + 0.002 · spikes

(the mean first; an angle worse than BlazePose's is penalised; the tail and the single-frame spikes a little).
One sweep over :data:`GRID` from :data:`START`, one parameter at a time, keeping a value only if it lowers the
objective by more than 0.005 (smaller differences are within what 15 camera-sequences of one person can tell
apart). The search that produced today's defaults ran in this order from the previous defaults plus
``world_faces_hip_ray``; the angle bands (``w_angle_trust``, ``w_angle_rate``) were then chosen by hand from the
values printed here, for the spike count (the objective weighs spikes only lightly).

Usage:
    python scripts/tune_totalcapture.py DIR            # search
    python scripts/tune_totalcapture.py DIR --report   # the current defaults on tuning and held-out takes
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict

import numpy as np

import physiopose as pp
from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.evaluation import accuracy as metrics
from physiopose.evaluation import totalcapture as tc
from physiopose.evaluation.core import TOTALCAPTURE_TUNING_SEQUENCES

START = DEFAULT_CONFIG
GRID: dict[str, list] = {
    "w_world": [0.5, 1.0, 2.0],
    "w_multi": [300.0, 1000.0, 3000.0],
    "lambda2": [0.3, 0.5, 0.8],
    "w_bone": [10.0, 30.0, 100.0],
    "visibility_floor": [0.0, 0.1, 0.3],
    "lambda4": [1.0, 3.0, 10.0],
    "w_sight": [10000.0, 30000.0, 100000.0],
    "cutoff_hz": [8.0, 10.0, 12.0, 15.0],
    "ratio_measurement_std": [0.15, 0.3, 0.6],
    "angle_trust_deg": [15.0, 25.0, 40.0],
    "angle_rate_deg": [5.0, 10.0, 15.0],
}


def load(root: str, tuning: bool) -> list[tc.CameraSequence]:
    cal = tc.read_calibration(f"{root}/totalcapture_dataset/calibration_params.json")
    out = []
    for subject, seq, cam, lf, gf in tc.find_sequences(root, ("S1",)):
        if (seq in TOTALCAPTURE_TUNING_SEQUENCES) != tuning:
            continue
        cs = tc.load_camera_sequence(lf, gf, cal[cam], subject, seq, cam)
        if cs.reprojection_px <= tc.MAX_REPROJECTION_PX:
            out.append(cs)
    return out


def score(args: tuple[tc.CameraSequence, dict | None]) -> dict[str, np.ndarray]:
    """Angle errors (and spike counts) of one camera-sequence; ``cfg`` None scores BlazePose's world landmarks."""
    s, cfg = args
    if cfg is None:
        est = s.world
    else:
        est = pp.refine_sequence(
            s.normalized, s.world, s.visibility, tc.FPS, s.calibration.camera, config=RefinementConfig(**cfg)
        ).world
    reference = s.scored_reference()  # not the frames off the subject, as physiopose evaluate
    err = metrics.angle_errors(est, reference)
    err["spikes"] = np.array([sum(int(v.sum()) for v in metrics.angle_spikes(est, reference).values())])
    return err


def evaluate(seqs: list[tc.CameraSequence], cfg: dict | None, pool: ProcessPoolExecutor) -> dict[str, float]:
    out = list(pool.map(score, [(s, cfg) for s in seqs]))
    per = {k: float(np.nanmean(np.concatenate([o[k] for o in out]))) for k in ANGLE_NAMES}
    pooled = {k: np.concatenate([o[k] for o in out]) for k in ANGLE_NAMES}
    return {
        **per,
        "mean": float(np.mean(list(per.values()))),
        "p95": metrics.angle_error_percentile(pooled, 95.0),
        "spikes": float(sum(o["spikes"][0] for o in out)),
    }


def objective(r: dict[str, float], bp: dict[str, float]) -> float:
    worse = sum(max(0.0, r[k] - bp[k]) for k in ANGLE_NAMES)
    return r["mean"] + 2.0 * worse + 0.02 * r["p95"] + 0.002 * r["spikes"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root")
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    with ProcessPoolExecutor(a.workers) as pool:
        if a.report:
            for split, tuning in (("tuning", True), ("held-out", False)):
                seqs = load(a.root, tuning)
                bp, r = evaluate(seqs, None, pool), evaluate(seqs, asdict(DEFAULT_CONFIG), pool)
                print(
                    f"{split}: BlazePose {bp['mean']:.2f} deg (p95 {bp['p95']:.1f}), physiopose {r['mean']:.2f} deg "
                    f"(p95 {r['p95']:.1f}, spikes {r['spikes']:.0f})"
                )
            return
        seqs = load(a.root, True)
        bp = evaluate(seqs, None, pool)
        cur = asdict(START)
        best = objective(evaluate(seqs, cur, pool), bp)
        print(f"start: objective {best:.3f}", flush=True)
        for k, values in GRID.items():
            for v in values:
                if cur[k] == v:
                    continue
                trial = {**cur, k: v}
                r = evaluate(seqs, trial, pool)
                o = objective(r, bp)
                print(
                    f"  {k}={v}: objective {o:.3f}, mean {r['mean']:.2f}, p95 {r['p95']:.1f}, spikes {r['spikes']:.0f}",
                    flush=True,
                )
                if o < best - 0.005:
                    best, cur = o, trial
            print(f"-> {k} = {cur[k]}", flush=True)
        print({k: v for k, v in cur.items() if v != getattr(START, k)} or "the start is the optimum")


if __name__ == "__main__":
    main()
