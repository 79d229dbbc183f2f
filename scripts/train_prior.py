"""Train the shipped posture prior, reproducibly, and write its provenance next to the weights.

    python scripts/train_prior.py /work/cache/Blaze2Cap -o src/physiopose/data/prior/default.npz

The defaults are the shipped prior's recipe (512×3 hidden, 40 rounds, arms recombined on half the samples, one
PyTorch thread: the result depends on the thread count); the first shipped prior was
``--hidden 256,256,256 --rounds 10 --mix-arms 0 --threads 2``.

Data (a local copy of the BlazeWild/Blaze2Cap layout; nothing of it is committed):

* **training**: TotalCapture ground-truth joint centres of subjects S3, S4, S5 (``--subjects``), seen through
  random virtual cameras (:mod:`physiopose.prior.synthesis`);
* **BlazePose's error model**: S1's *tuning* takes (acting3, freestyle1), BlazePose heavy against the ground
  truth, the same split as ``scripts/tune_totalcapture.py``;
* **validation** (printed and stored in the metadata): S1's *held-out* takes (freestyle2, freestyle3), the prior
  applied to BlazePose's own 2D, its limb inclinations against the ground truth's, beside the world landmarks'.

* **more poses** (``--cmu-bvh DIR``): the CMU Graphics Lab Motion Capture Database (free for research and
  commercial use), as the ``.bvh`` files of DragonForgedTheArtist/IClone-CMU-Mocap (``All_BVH/subjects/*/``;
  subjects 1, 2, 3, 5, 6, 7: playground climbing, walking, punching, swordplay, washing, dance, basketball). That
  conversion put CMU's motion onto one game character (iClone's CC_Base rig: shanks 0.50 m, forearms longer than
  upper arms), so each take's segments are rescaled to the TotalCapture training bodies' median lengths
  (:func:`physiopose.prior.synthesis.with_segment_lengths`): CMU's joint angles on measured people's proportions.
  ``--cmu-amc DIR`` adds CMU's own ASF/AMC files (cyun9601/CMU-MOCAP-Data, subjects 1–3) for the takes the BVH
  folder lacks (a take in both is read once, from the BVH), rescaled the same way.

Subject S2 is never read (the team's independent check). TotalCapture is licensed for research use only, so the
shipped model is too: the metadata and the README say so.

Needs PyTorch (``pip install torch==2.13.0``, the CPU build); the runtime does not.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from physiopose.engine.posture_prior.features import TAPS_S
from physiopose.evaluation.totalcapture import find_sequences, load_camera_sequence, read_calibration
from physiopose.prior.mocap import read_mocap_file, read_totalcapture
from physiopose.prior.synthesis import fit_error_model, segment_lengths, with_segment_lengths
from physiopose.prior.training import TrainingOptions, train
from physiopose.prior.validation import blazepose_pairs, validate

TRAINING_SUBJECTS = ("S3", "S4", "S5")
TUNING = ("acting3", "freestyle1")
HELD_OUT = ("freestyle2", "freestyle3")
LICENCE = (
    "Trained on TotalCapture (University of Surrey) ground truth of subjects S3, S4, S5; TotalCapture is licensed "
    "for non-commercial research use only, so this model is for research use only."
)
CMU_LICENCE = (
    " Also trained on the CMU Graphics Lab Motion Capture Database (mocap.cs.cmu.edu; free for research and "
    "commercial use), subjects 1, 2, 3, 5, 6, 7 (BVH of DragonForgedTheArtist/IClone-CMU-Mocap, ASF/AMC of "
    "cyun9601/CMU-MOCAP-Data), segments rescaled to the TotalCapture bodies' lengths."
)
CMU_ASF_MAPPING = {
    # BlazePose landmark → the CMU bone whose end is the joint
    "left_shoulder": "lclavicle", "right_shoulder": "rclavicle", "left_elbow": "lhumerus", "right_elbow": "rhumerus",
    "left_wrist": "lradius", "right_wrist": "rradius", "left_hip": "lhipjoint", "right_hip": "rhipjoint",
    "left_knee": "lfemur", "right_knee": "rfemur", "left_ankle": "ltibia", "right_ankle": "rtibia",
}  # fmt: skip
CC_BASE_MAPPING = {
    # BlazePose landmark → the joint of iClone's CC_Base rig where its segment starts
    "left_shoulder": "CC_Base_L_Upperarm", "right_shoulder": "CC_Base_R_Upperarm",
    "left_elbow": "CC_Base_L_Forearm", "right_elbow": "CC_Base_R_Forearm",
    "left_wrist": "CC_Base_L_Hand", "right_wrist": "CC_Base_R_Hand",
    "left_hip": "CC_Base_L_Thigh", "right_hip": "CC_Base_R_Thigh",
    "left_knee": "CC_Base_L_Calf", "right_knee": "CC_Base_R_Calf",
    "left_ankle": "CC_Base_L_Foot", "right_ankle": "CC_Base_R_Foot",
}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="local copy of the Blaze2Cap layout")
    ap.add_argument("-o", "--output", type=Path, default=Path("src/physiopose/data/prior/default.npz"))
    ap.add_argument("--subjects", default="S3,S4,S5", help="training subjects (never S2)")
    ap.add_argument("--hidden", default="512,512,512")
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--samples-per-round", type=int, default=200_000)
    ap.add_argument("--epochs-per-round", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--augment",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="mirrored and rescaled bodies (off for the shipped prior, which was made with --no-augment)",
    )
    ap.add_argument("--augment-scale", type=float, default=0.06, help="with --augment: segment rescaling (0: mirror)")
    ap.add_argument("--dropout", type=float, default=0.0, help="dropout after each hidden layer while training")
    ap.add_argument("--mix-arms", type=float, default=0.5, help="share of samples given another frame's arms")
    ap.add_argument("--split-arms", type=float, default=0.0, help="of those, the share with a second frame's right arm")
    ap.add_argument(
        "--flex-elbows", type=float, default=0.0, help="share of elbows bent or straightened about their hinge axis"
    )
    ap.add_argument("--flex-knees", type=float, default=0.0, help="share of knees bent or straightened likewise")
    ap.add_argument("--flex-std", type=float, default=30.0, help="with --flex-elbows/knees: the change's std (degrees)")
    ap.add_argument("--taps", default=None, help="tap delays in seconds, comma-separated (default: 0,0.1,0.2,0.3,0.4)")
    ap.add_argument("--threads", type=int, default=1, help="PyTorch threads (the result depends on it)")
    ap.add_argument("--single-frame", action="store_true", help="the current frame only (no temporal taps)")
    ap.add_argument("--cmu-bvh", type=Path, default=None, help="folder of the CMU .bvh files (CC_Base rig) to add")
    ap.add_argument("--cmu-amc", type=Path, default=None, help="folder of CMU .asf/.amc files (takes not in --cmu-bvh)")
    ap.add_argument(
        "--cmu-use",
        choices=("all", "arms"),
        default="all",
        help="CMU's frames as samples of their own (all) or only as the recombined arms' donors, beside TotalCapture's",
    )
    args = ap.parse_args(argv)
    subjects = [s for s in args.subjects.split(",") if s]
    if not set(subjects) <= set(TRAINING_SUBJECTS):
        ap.error(f"train on {', '.join(TRAINING_SUBJECTS)} only (S1 is the development set; the others are held out)")
    t0 = time.perf_counter()
    mocap = read_totalcapture(args.root, subjects)
    names = [f"TotalCapture/{m.name}" for m in mocap]
    lengths = np.mean([segment_lengths(m.joints) for m in mocap], axis=0)
    cmu_takes: set[str] = set()
    for folder, suffix, mapping, what in (
        (args.cmu_bvh, "bvh", CC_BASE_MAPPING, "IClone-CMU-Mocap BVH"),
        (args.cmu_amc, "amc", CMU_ASF_MAPPING, "CMU ASF/AMC"),
    ):
        if folder is None:
            continue
        files = sorted(folder.glob(f"*.{suffix}"))
        if not files:
            ap.error(f"{folder}: no .{suffix} files")
        n0 = len(mocap)
        for f in files:
            take = "_".join(f"{int(x):02d}" for x in f.stem.split("_"))  # 002_05 (BVH) and 02_05 (AMC) alike
            if take in cmu_takes:
                continue
            cmu_takes.add(take)
            m = read_mocap_file(f, mapping, up="y", units="cm")
            m.joints = with_segment_lengths(m.joints, lengths)
            if m.fps > 90:  # CMU's 120 frames/s → 60: frames are drawn by count, so a second weighs as much as TC's
                m.joints, m.fps = m.joints[::2], m.fps / 2
            mocap.append(m)
            names.append(f"CMU/{f.name} ({what}, segments rescaled)")
        print(f"CMU {what}: {len(mocap) - n0} takes, {sum(len(m.joints) for m in mocap[n0:])} frames")
    cal = read_calibration(args.root / "totalcapture_dataset" / "calibration_params.json")

    def s1(takes):
        seqs = []
        for s, q, c, lf, gf in find_sequences(args.root, ("S1",), sequences=takes):
            cs = load_camera_sequence(lf, gf, cal[c], s, q, c)
            if cs.reprojection_px <= 40.0:
                seqs.append(cs)
        return seqs

    tuning, held_out = s1(TUNING), s1(HELD_OUT)
    error_model = fit_error_model(blazepose_pairs(tuning))
    print(f"error model from {len(tuning)} S1 tuning camera-sequences: p_gross {error_model.p_gross:.3f}")
    taps = tuple(float(t) for t in args.taps.split(",")) if args.taps else TAPS_S
    options = TrainingOptions(
        hidden=tuple(int(h) for h in args.hidden.split(",")),
        rounds=args.rounds,
        samples_per_round=args.samples_per_round,
        epochs_per_round=args.epochs_per_round,
        seed=args.seed,
        taps_s=(0.0,) if args.single_frame else taps,
        augment=args.augment,
        augment_scale_std=args.augment_scale,
        dropout=args.dropout,
        mix_arms=args.mix_arms,
        split_arms=args.split_arms,
        flex_elbows=args.flex_elbows,
        flex_std_deg=args.flex_std,
        flex_knees=args.flex_knees,
        threads=args.threads,
    )
    meta = {
        "licence": LICENCE + (CMU_LICENCE if cmu_takes else ""),
        "training_data": [
            {"name": n, "frames": len(m.joints), "fps": m.fps, "sha256": m.sha256}
            for n, m in zip(names, mocap, strict=True)
        ],
        "error_model_data": [f"TotalCapture/{c.name} (BlazePose heavy, Blaze2Cap)" for c in tuning],
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    bodies, donors = mocap, None
    if cmu_takes and args.cmu_use == "arms":  # CMU's arms on TotalCapture's trunks and legs, TC's own arms too
        if args.mix_arms <= 0:
            ap.error("--cmu-use arms needs --mix-arms > 0")
        meta["cmu_use"] = "arm donors only"
        bodies, donors = mocap[: len(mocap) - len(cmu_takes)], ([m.joints for m in mocap], [m.fps for m in mocap])
    prior = train([m.joints for m in bodies], [m.fps for m in bodies], error_model, options, meta, arm_donors=donors)
    figures = {"held_out": validate(prior, held_out), "tuning": validate(prior, tuning)}
    prior.meta["validation"] = figures
    print(json.dumps(figures, indent=1))
    out = prior.save(args.output)
    out.with_suffix(".json").write_text(json.dumps(prior.meta, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
