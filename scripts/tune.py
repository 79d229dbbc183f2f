"""Reproducible tuning of the cost weights and λ parameters (physiopose.engine.config) on development data only.

Tuning set:   pose2sim-single cam01 and cam03 (against the leave-one-out multi-view reference of each view,
              data/reference/pose2sim-single/reference.npz) and synthetic recordings with seeds 0 and 1.
Held-out set: pose2sim-single cam02 and cam04, synthetic seeds 10 and 11 — never looked at while tuning;
              ``--report`` prints them for the chosen configuration.

Objective (lower is better), averaged over the tuning recordings, relative to BlazePose's world landmarks:
    MPJPE_3D(refined) / MPJPE_3D(BlazePose) + angle_error(refined) / angle_error(BlazePose)
    + 0.05 · log10(bone_variance(refined) / bone_variance(BlazePose))
Search: coordinate descent over log-spaced grids, three sweeps, from each of the fixed starting points STARTS
below (our first guesses made before looking at any data; a line-of-sight-dominated guess following the team's
measurement that BlazePose's 2D is far better than its depth; and the paper's equations with unit weights); the
best end point wins (coordinate descent is path dependent, the objective has local minima). A change is kept only
if it lowers the objective by more than 0.002 (smaller gains are within the noise of 4 short recordings).

The grid of ratio_measurement_std stops at 0.3 on purpose: larger values make the Kalman filter trust its prior so
much that it barely learns a person within a few hundred frames, against the specification ("learns the
individual's anatomy from confident frames"). On these short recordings of one near-average person that looks
better (cam03 alone drives the objective down; the synthetic people, whose ratios differ from the prior, get
worse), so it is excluded as a design constraint rather than left to the search. w_W is fixed at 1 (only weight ratios
matter) and λ2 = λ3 = 0.5 (see physiopose.engine.config). The result is what physiopose.engine.config's defaults hold.

Usage:
    python scripts/tune.py            # search, print the best configuration
    python scripts/tune.py --report   # evaluate the current defaults on tuning and held-out recordings
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

import physiopose as pp
from physiopose.engine.config import DEFAULT_CONFIG, RefinementConfig
from physiopose.evaluation import accuracy as metrics
from physiopose.synthetic import synthetic_recording

ROOT = Path(__file__).resolve().parents[1]
TUNING_VIEWS = ("cam01", "cam03")
HELD_OUT_VIEWS = ("cam02", "cam04")
TUNING_SEEDS = (0, 1)
HELD_OUT_SEEDS = (10, 11)

_FIRST_GUESS = RefinementConfig(
    w_world=1.0,
    w_sight=400.0,
    w_bone=50.0,
    w_multi=50.0,
    lambda1=0.05,
    lambda4=3.0,
    consistency_gain=2.0,
    ratio_prior_std=0.06,
    ratio_measurement_std=0.10,
    visibility_floor=0.3,
    world_faces_hip_ray=False,
)
STARTS: dict[str, RefinementConfig] = {
    "first guess": _FIRST_GUESS,
    "line of sight dominated": _FIRST_GUESS.with_(w_sight=30000.0, lambda1=0.0),
    "unit weights": _FIRST_GUESS.with_(w_sight=1.0, w_bone=1.0, w_multi=1.0, lambda1=1.0),
}
MIN_GAIN = 0.002

GRID: dict[str, list[float]] = {
    "w_sight": [1, 10, 100, 1000, 3000, 10000, 30000, 100000, 300000, 1000000],
    "lambda1": [0.0, 0.001, 0.003, 0.01, 0.03, 0.1, 1.0],
    "w_bone": [1, 3, 10, 30, 100, 300, 1000, 3000],
    "w_multi": [1, 10, 30, 100, 300, 1000, 3000, 10000, 30000],
    "lambda4": [0.5, 1.5, 3.0, 6.0],
    "visibility_floor": [0.0, 0.3, 0.5, 0.7],
    "consistency_gain": [0.0, 1.0, 3.0],
    "ratio_measurement_std": [0.03, 0.1, 0.3],  # capped: see the module docstring
    "world_faces_hip_ray": [False, True],
}


def load_view(view: str) -> dict:
    lm = np.load(ROOT / "data/landmarks/pose2sim-single" / f"{view}.npz")
    ref = np.load(ROOT / "data/reference/pose2sim-single/reference.npz")
    camera = pp.Camera.from_matrix(ref[f"K_{view}"], int(lm["width"]), int(lm["height"]))
    return {
        "name": f"pose2sim-single/{view}",
        "normalized": lm["normalized"],
        "world": lm["world"],
        "visibility": lm["visibility"],
        "fps": float(lm["fps"]),
        "camera": camera,
        "reference": ref[f"loo_{view}"].astype(float),
    }


def load_synthetic(seed: int) -> dict:
    rec = synthetic_recording(n_frames=240, seed=seed)
    return {
        "name": f"synthetic/seed{seed}",
        "normalized": rec.normalized,
        "world": rec.world,
        "visibility": rec.visibility,
        "fps": rec.fps,
        "camera": rec.camera,
        "reference": rec.true_world,
    }


def evaluate(rec: dict, config: RefinementConfig) -> dict:
    res = pp.refine_sequence(
        rec["normalized"], rec["world"], rec["visibility"], rec["fps"], rec["camera"], config=config
    )
    ref = rec["reference"]
    out = {}
    for method, x in (("blazepose", rec["world"]), ("refined", res.world)):
        out[method] = {
            "mpjpe_mm": 1000 * metrics.mpjpe(x, ref),
            "mpjpe_xy_mm": 1000 * metrics.mpjpe(x, ref, plane="xy"),
            "angle_deg": metrics.mean_angle_error(x, ref),
            "bone_var_mm2": metrics.bone_length_variance(x, ref)["mean"],
        }
    out["iterations"] = float(np.mean(res.iterations[res.detected]))
    return out


def objective_terms(results: list[dict]) -> np.ndarray:
    """Per-recording objective (lower is better)."""
    terms = []
    for r in results:
        b, o = r["blazepose"], r["refined"]
        terms.append(
            o["mpjpe_mm"] / b["mpjpe_mm"]
            + o["angle_deg"] / b["angle_deg"]
            + 0.05 * math.log10(o["bone_var_mm2"] / b["bone_var_mm2"])
        )
    return np.array(terms)


def objective(results: list[dict]) -> float:
    return float(np.mean(objective_terms(results)))


def run(recs: list[dict], config: RefinementConfig) -> tuple[float, list[dict]]:
    results = [evaluate(r, config) for r in recs]
    return objective(results), results


def search(recs: list[dict], start: RefinementConfig, sweeps: int = 3) -> RefinementConfig:
    best_cfg = start
    best, _ = run(recs, best_cfg)
    print(f"start objective {best:.4f}", flush=True)
    for sweep in range(sweeps):
        for name, values in GRID.items():
            for v in values:
                if getattr(best_cfg, name) == v:
                    continue
                cfg = best_cfg.with_(**{name: v})
                obj, _ = run(recs, cfg)
                if obj < best - MIN_GAIN:
                    best, best_cfg = obj, cfg
                    print(f"  sweep {sweep}: {name} = {v:g} -> {obj:.4f}", flush=True)
        print(f"after sweep {sweep}: {best:.4f}", flush=True)
    return best_cfg


def print_table(title: str, recs: list[dict], results: list[dict]) -> None:
    print(f"\n{title}")
    print(
        f"{'recording':28s} {'MPJPE3D bp→ref mm':>20s} {'MPJPExy bp→ref mm':>20s} {'angle bp→ref °':>17s} "
        f"{'bone var bp→ref mm²':>22s} {'iters':>6s}"
    )
    for rec, r in zip(recs, results, strict=True):
        b, o = r["blazepose"], r["refined"]
        print(
            f"{rec['name']:28s} {b['mpjpe_mm']:9.1f} → {o['mpjpe_mm']:7.1f} {b['mpjpe_xy_mm']:9.1f} → "
            f"{o['mpjpe_xy_mm']:7.1f} {b['angle_deg']:7.2f} → {o['angle_deg']:6.2f} {b['bone_var_mm2']:10.0f} → "
            f"{o['bone_var_mm2']:8.1f} {r['iterations']:6.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--report", action="store_true", help="evaluate the defaults on tuning and held-out data")
    ap.add_argument("--sweeps", type=int, default=3)
    args = ap.parse_args(argv)
    tuning = [load_view(v) for v in TUNING_VIEWS] + [load_synthetic(s) for s in TUNING_SEEDS]
    if args.report:
        held = [load_view(v) for v in HELD_OUT_VIEWS] + [load_synthetic(s) for s in HELD_OUT_SEEDS]
        for title, recs in (("TUNING recordings", tuning), ("HELD-OUT recordings", held)):
            obj, results = run(recs, DEFAULT_CONFIG)
            print_table(f"{title} (objective {obj:.4f})", recs, results)
        return 0
    t0 = time.perf_counter()
    ends = {}
    for label, start in STARTS.items():
        print(f"== start: {label}", flush=True)
        cfg = search(tuning, start, args.sweeps)
        ends[label] = (run(tuning, cfg)[0], cfg)
    best_label = min(ends, key=lambda k: ends[k][0])
    for label, (obj, _) in ends.items():
        print(f"end point from '{label}': objective {obj:.4f}")
    cfg = ends[best_label][1]
    tuned = {k: cfg.to_dict()[k] for k in GRID}
    print(f"\nsearch took {time.perf_counter() - t0:.0f} s; tuned values:")
    print(json.dumps(tuned, indent=2))
    differ = {k: (v, getattr(DEFAULT_CONFIG, k)) for k, v in tuned.items() if v != getattr(DEFAULT_CONFIG, k)}
    print(
        "physiopose.engine.config defaults agree" if not differ else f"differs from physiopose.engine.config: {differ}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
