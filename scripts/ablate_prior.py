"""Ablation of the posture prior on TotalCapture S1: one line per variant and split (tuning, held-out, all).

    python scripts/ablate_prior.py DIR                                   # the table of docs/PRIOR.md
    python scripts/ablate_prior.py DIR --variant 'p.npz' '{"w_prior": 10}'   # any prior file and config changes

``DIR`` is a local copy of the Blaze2Cap layout. Every variant refines S1's 30 camera-sequences that pass the
calibration check (intrinsics known unless ``--no-intrinsics``), with bone ratios reset per camera-sequence, and
is scored against the Vicon joint centres: pooled over frames and the eight body angles, the mean angle error,
its 95th percentile, the share of angle errors under 12°, single-frame spikes
(:func:`physiopose.evaluation.accuracy.angle_spikes`),
mean 3D and XY joint error per camera-sequence (mm), mean bone-length variance (mm²), and each angle's mean
error; frames whose landmarks are not on the subject are not scored (as in ``physiopose evaluate``;
``--score-off-subject`` scores them). ``blazepose`` as the prior scores BlazePose's world landmarks. Subject S2 is
never read.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

import physiopose as pp
from physiopose.engine.angles import ANGLE_NAMES
from physiopose.evaluation import accuracy as metrics
from physiopose.evaluation import totalcapture as tc
from physiopose.evaluation.core import TOTALCAPTURE_TUNING_SEQUENCES

DEFAULT_VARIANTS: list[tuple[str, dict]] = [
    ("blazepose", {}),
    ("none", {}),
    ("default", {}),
    ("default", {"w_prior": 1.0}),
    ("default", {"w_prior": 2.0}),
    ("default", {"w_prior": 4.0}),
    ("default", {"w_prior": 10.0}),
    ("default", {"prior_world_factor": 1.0}),
    ("default", {"prior_world_factor": 0.0}),
    ("default", {"prior_sigma": 0.5}),
    ("default", {"prior_torso": "spine"}),
    ("default", {"w_angle_trust": 0.0}),
    ("default", {"w_angle_rate": 0.0}),
]


def load(root: str) -> list[tc.CameraSequence]:
    cal = tc.read_calibration(f"{root}/totalcapture_dataset/calibration_params.json")
    out = []
    for subject, seq, cam, lf, gf in tc.find_sequences(root, ("S1",)):
        cs = tc.load_camera_sequence(lf, gf, cal[cam], subject, seq, cam)
        if cs.reprojection_px <= tc.MAX_REPROJECTION_PX:
            out.append(cs)
    return out


def score(args: tuple) -> tuple:
    s, prior, changes, intrinsics, off_subject = args
    reference = s.reference if off_subject else s.scored_reference()
    if prior == "blazepose":
        est = s.world
    else:
        cfg = pp.RefinementConfig(prior=prior).with_(**changes)
        cam = s.calibration.camera if intrinsics else None
        est = pp.refine_sequence(s.normalized, s.world, s.visibility, tc.FPS, cam, config=cfg).world
    err = metrics.angle_errors(est, reference)
    spikes = sum(int(v.sum()) for v in metrics.angle_spikes(est, reference).values())
    j3 = float(np.nanmean(metrics.joint_errors(est, reference, "3d"))) * 1e3
    jxy = float(np.nanmean(metrics.joint_errors(est, reference, "xy"))) * 1e3
    bone_var = float(np.mean(list(metrics.bone_length_variance(est).values())))
    return s.sequence in TOTALCAPTURE_TUNING_SEQUENCES, err, spikes, j3, jxy, bone_var


def summary_lines(rows: list[tuple], label: str) -> list[str]:
    out = []
    for split in ("tuning", "held-out", "all"):
        sel = [r for r in rows if split == "all" or r[0] == (split == "tuning")]
        pooled = {k: np.concatenate([r[1][k] for r in sel]) for k in ANGLE_NAMES}
        allv = np.concatenate(list(pooled.values()))
        allv = allv[np.isfinite(allv)]
        per = " ".join(f"{np.nanmean(pooled[k]):5.1f}" for k in ANGLE_NAMES)
        out.append(
            f"{label:44s} {split:8s} mean {allv.mean():6.2f} p95 {np.percentile(allv, 95):5.1f} "
            f"<12° {100 * (allv < 12).mean():5.1f}% spikes {sum(r[2] for r in sel):3d} "
            f"3D {np.mean([r[3] for r in sel]):6.1f} XY {np.mean([r[4] for r in sel]):5.1f} "
            f"bone var {np.mean([r[5] for r in sel]):5.0f} | {per}"
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("PRIOR", "JSON"),
                    help="a prior (default, none, blazepose or a file) and config changes as JSON")  # fmt: skip
    ap.add_argument("--no-intrinsics", action="store_true")
    ap.add_argument("--score-off-subject", action="store_true", help="also score frames off the subject")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    variants = [(p, json.loads(c)) for p, c in a.variant] if a.variant else DEFAULT_VARIANTS
    seqs = load(a.root)
    print(f"{len(seqs)} camera-sequences; angles: {', '.join(ANGLE_NAMES)}", flush=True)
    with ProcessPoolExecutor(a.workers) as pool:
        for prior, changes in variants:
            t0 = time.perf_counter()
            rows = list(pool.map(score, [(s, prior, changes, not a.no_intrinsics, a.score_off_subject) for s in seqs]))
            label = prior + (" " + json.dumps(changes) if changes else "")
            print("\n".join(summary_lines(rows, label)) + f"   ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
