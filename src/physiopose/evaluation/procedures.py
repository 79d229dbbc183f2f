"""The ways to evaluate: a calibrated multi-view recording, one video's landmarks against a reference file, or
TotalCapture's motion capture with BlazePose landmarks (:func:`evaluate_totalcapture`)."""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from physiopose.engine.camera import Camera
from physiopose.evaluation.core import (
    TOTALCAPTURE_TUNING_SEQUENCES,
    Evaluation,
    SequenceInput,
    evaluate_sequences,
    split_of,
    write_results,
)


def _load_landmarks(path: Path) -> Any:
    """A BlazePose landmark ``.npz`` (:meth:`physiopose.io.LandmarkSequence.load_npz`), or a landmark table/JSON
    (:func:`physiopose.io.read_landmarks`), as a :class:`physiopose.io.LandmarkSequence` with a known frame rate."""
    from physiopose.io import LandmarkSequence, read_landmarks

    if path.suffix.lower() == ".npz":
        return LandmarkSequence.load_npz(path)
    s = read_landmarks(path)
    if s.fps is None:
        raise ValueError(f"{path}: frame rate unknown (fewer than two frames)")
    s.fps = float(s.fps)
    return s


def landmarks_for_recording(
    recording_dir: Path,
    cache_dir: Path,
    names: Sequence[str],
    landmarks_dir: Path | None = None,
    progress: bool = False,
) -> dict[str, Path]:
    """BlazePose landmark files for each view: ``landmarks_dir/<view>.npz`` if given, else the cache
    ``cache_dir/<view>.npz``, extracting (and caching) the ones missing from ``<recording_dir>/<view>.mp4``."""
    from physiopose.capture import extract_landmarks

    out: dict[str, Path] = {}
    for n in names:
        if landmarks_dir is not None:
            f = landmarks_dir / f"{n}.npz"
            if f.is_file():
                out[n] = f
                continue
        f = cache_dir / f"{n}.npz"
        if not f.is_file():
            video = recording_dir / f"{n}.mp4"
            if not video.is_file():
                continue
            extract_landmarks(video, progress=progress).save_npz(f)
        out[n] = f
    return out


def evaluate_multiview(
    recording_dir: str | Path,
    outdir: str | Path,
    *,
    landmarks_dir: str | Path | None = None,
    tuning_views: Sequence[str] | None = None,
    views: Sequence[str] | None = None,
    height_m: float | None = None,
    report: bool = True,
    command: str | None = None,
    progress: bool = False,
    opensim: bool = False,
) -> Evaluation:
    """Evaluate every view of a calibrated multi-view recording against its leave-one-out reference.

    BlazePose landmarks come from ``landmarks_dir`` if given, else from ``OUTDIR/landmarks/`` (extracted from the
    videos on first use and cached there). The reference (:func:`physiopose.multiview.build_reference`) is saved
    as ``OUTDIR/reference.npz``. Each view is refined with its calibrated K and its *video's* image size.
    With ``opensim``, OpenSim's joint angles from the reference, BlazePose and the refinement are compared
    (:mod:`physiopose.evaluation.opensim_angles`; ``results["opensim"]``, runs in ``OUTDIR/opensim/``).
    """
    if opensim:
        from physiopose.opensim import import_opensim

        import_opensim()  # say it before any work
    from physiopose.multiview import build_reference, find_calibration

    rdir = Path(recording_dir)
    out = Path(outdir)
    if not rdir.is_dir():
        raise FileNotFoundError(f"recording directory not found: {rdir}")
    calib = find_calibration(rdir)
    names = [n for n in calib if views is None or n in views]
    lm_files = landmarks_for_recording(
        rdir, out / "landmarks", names, None if landmarks_dir is None else Path(landmarks_dir), progress
    )
    if len(lm_files) < 3:
        raise ValueError(f"a leave-one-out reference needs at least 3 views with landmarks, got {sorted(lm_files)}")
    # build_reference reads <landmarks_dir>/<view>.npz: gather the chosen files in one folder when they differ
    dirs = {p.parent for p in lm_files.values()}
    if len(dirs) == 1:
        lm_dir = dirs.pop()
    else:
        lm_dir = out / "landmarks"
        lm_dir.mkdir(parents=True, exist_ok=True)
        for p in lm_files.values():
            if p.parent != lm_dir:
                (lm_dir / p.name).write_bytes(p.read_bytes())
    ref = build_reference(rdir, lm_dir, {n: calib[n] for n in lm_files}, extract_missing=False)
    ref.save(out / "reference.npz")
    noise = ref.stats()
    seqs = []
    for n in ref.names:
        cap = ref.landmarks[n]
        T = len(ref.time_s)
        cam = ref.cameras[n]  # K with the video's image size (build_reference applied with_image_size)
        seqs.append(
            SequenceInput(
                name=n,
                split=split_of(rdir.name, n, tuning_views),
                normalized=cap.normalized[:T],
                world=cap.world[:T],
                visibility=cap.visibility[:T],
                fps=float(cap.fps),
                camera=Camera.from_matrix(cam.K, cap.width, cap.height),
                reference=ref.loo[n],
                info={
                    "landmarks": str(lm_files[n]),
                    "video_size": [int(cap.width), int(cap.height)],
                    "calibrated_size": [int(calib[n].width), int(calib[n].height)],
                },
            )
        )
    ref_info = {
        "kind": "multi-view leave-one-out triangulation of BlazePose 2D landmarks (physiopose.multiview)",
        "file": str(out / "reference.npz"),
        "recording_dir": str(rdir),
        "note": "the reference of view k is triangulated from the other views only, in view k's camera frame; it "
        "is itself BlazePose-based, so errors common to all views are not measured",
        "noise": noise,
    }
    ev = evaluate_sequences(seqs, recording=rdir.name, reference_info=ref_info, height_m=height_m, command=command)
    if opensim:
        from physiopose.evaluation.opensim_angles import opensim_comparison
        from physiopose.io import to_jsonable

        times = {sq.name: np.arange(sq.reference.shape[0]) / sq.fps for sq in seqs}
        log = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else None
        ev.results["opensim"] = to_jsonable(
            opensim_comparison(ev.estimates, ev.references, times, out / "opensim", log=log)
        )
    write_results(ev, out)
    if report:
        from physiopose.evaluation.report import write_report

        write_report(ev, out)
    return ev


def evaluate_reference_file(
    reference: str | Path,
    landmarks: str | Path,
    outdir: str | Path,
    *,
    mapping: Mapping[Any, Any] | None = None,
    view: str | None = None,
    time_offset_s: float | None = None,
    extrinsics: str | Path | None = None,
    camera_name: str | None = None,
    convert_axes: bool | None = None,
    intrinsics: str | Path | None = None,
    split: str = "held-out",
    height_m: float | None = None,
    report: bool = True,
    command: str | None = None,
) -> Evaluation:
    """Evaluate one video's BlazePose landmarks against a reference file (TRC, C3D, CSV, NPZ).

    Args:
        reference, landmarks: the files (landmarks: BlazePose ``.npz``, landmark table or JSON).
        mapping: reference joint names → BlazePose (see :func:`physiopose.evaluation.references.map_to_blazepose`).
        view: view of a multi-view reference ``.npz`` (default: the landmarks file's stem).
        time_offset_s: ``t_reference = t_landmarks + offset``; None: 0 for a multi-view reference, else estimated
            by cross-correlation of the body angles.
        extrinsics, camera_name: calibration file with the camera's pose, to bring a lab-frame reference into the
            camera frame. TRC files are then read in raw (lab) axes unless ``convert_axes`` says otherwise.
        intrinsics: camera intrinsics for the refinement (:func:`physiopose.io.read_intrinsics`); default: K of the
            view in a multi-view reference, else the engine's default field of view.
        split: ``"tuning"`` or ``"held-out"`` label of this sequence.
    """
    from physiopose.evaluation import references as datasets

    rpath, lpath = Path(reference), Path(landmarks)
    lm = _load_landmarks(lpath)
    if view is None and rpath.suffix.lower() == ".npz":
        view = lpath.stem
    ca = (extrinsics is None) if convert_axes is None else convert_axes
    ref = datasets.load_reference(rpath, mapping, view=view, fps=lm.fps, convert_axes=ca)
    R = t = None
    if extrinsics is not None:
        R, t = datasets.extrinsics_from_calibration(extrinsics, camera_name or view)
    is_multiview = ref.source.endswith(f":{view}") and rpath.suffix.lower() == ".npz"
    offset = time_offset_s
    if offset is None and is_multiview:
        offset = 0.0
    aligned, used_offset = datasets.align_reference(ref, lm.time_s, lm.world, offset_s=offset, R=R, t=t)
    camera = None
    if intrinsics is not None:
        from physiopose.io import read_intrinsics

        camera = read_intrinsics(intrinsics, camera_name or view)
    elif is_multiview:
        with np.load(rpath, allow_pickle=False) as z:
            if f"K_{view}" in z.files and lm.width and lm.height:
                camera = Camera.from_matrix(z[f"K_{view}"], int(lm.width), int(lm.height))
    name = view or lpath.stem
    seq = SequenceInput(
        name=name,
        split=split,
        normalized=lm.normalized,
        world=lm.world,
        visibility=lm.visibility,
        fps=float(lm.fps),
        camera=camera,
        reference=aligned,
        info={"landmarks": str(lpath)},
    )
    ref_info = {
        "kind": f"reference file ({rpath.suffix.lstrip('.').upper()})",
        "file": str(rpath),
        "frame": "camera (extrinsics applied)" if R is not None else ref.frame,
        "time_offset_s": used_offset,
        "time_offset": "given"
        if time_offset_s is not None
        else ("same clock" if is_multiview else "estimated by cross-correlation of body angles"),
        "mapping": {str(k): v for k, v in ref.mapping.items()},
        "extrinsics": None if extrinsics is None else {"file": str(extrinsics), "camera": camera_name or view},
    }
    if R is None and ref.frame == "lab":
        ref_info["warning"] = (
            "the reference is in lab axes and no extrinsics were given: MPJPE 3D/XY assume its "
            "axes coincide with the camera's; PA-MPJPE and body angles do not depend on the axes"
        )
    ev = evaluate_sequences([seq], recording=lpath.stem, reference_info=ref_info, height_m=height_m, command=command)
    out = Path(outdir)
    write_results(ev, out)
    if report:
        from physiopose.evaluation.report import write_report

        write_report(ev, out)
    return ev


TOTALCAPTURE_BLOCK_S = 2.0
"""Length (s) of the blocks of frames the TotalCapture route's Wilcoxon tests run on."""


def _progress_printer(enabled: bool) -> Any:
    import sys

    if not (enabled and sys.stderr.isatty()):
        return None

    def show(k: int, n: int, name: str) -> None:
        print(f"\r[{k + 1}/{n}] {name:<40}", end="" if k + 1 < n else "\n", file=sys.stderr, flush=True)

    return show


def evaluate_totalcapture(
    root: str | Path,
    outdir: str | Path,
    *,
    subjects: Sequence[str] = ("S1",),
    sequences: Sequence[str] | None = None,
    cameras: Sequence[int] | None = None,
    intrinsics: bool = True,
    max_reprojection_px: float = 40.0,
    score_off_subject: bool = False,
    report: bool = True,
    command: str | None = None,
    progress: bool = False,
) -> Evaluation:
    """Evaluate every camera-sequence of a local TotalCapture copy (:mod:`physiopose.evaluation.totalcapture`).

    Each camera-sequence (``"S1/acting3/cam1"``: one camera's view of one take) is one sequence of the evaluation,
    processed in the order subject, take, camera; ``person`` is the subject (so ``refined_reused`` carries the bone
    ratios from camera to camera and take to take of one subject). Its reference is the Vicon ground truth in that
    camera's frame, shifted by the lag estimated on BlazePose's raw 2D (:func:`totalcapture.align`); every method
    is scored with that lag. Takes in :data:`TOTALCAPTURE_TUNING_SEQUENCES` are ``"tuning"``, the others
    ``"held-out"``.

    Args:
        root: the folder holding ``blazeposeall/`` and ``totalcapture_dataset/``.
        subjects, sequences, cameras: what to evaluate (default: every take and camera of S1).
        intrinsics: refine with the calibrated camera (True) or with ``camera=None``, the engine's default field of
            view (False). The lag and the calibration check always use the calibration.
        max_reprojection_px: a camera-sequence whose median reprojection distance (ground truth vs BlazePose's 2D,
            at its lag) exceeds this is not scored; it is listed in ``results["rejected"]``, the report and the CLI.
        score_off_subject: also score the frames whose landmarks are not on the subject
            (:func:`physiopose.evaluation.totalcapture.off_subject_frames`; by default they are counted in each
            sequence's ``info["off_subject_frames"]`` and ``results["excluded_frames"]``, and not scored).

    Statistics run on 2 s blocks of frames (:data:`TOTALCAPTURE_BLOCK_S`), not on single frames.

    Raises:
        FileNotFoundError: ``root`` is not a TotalCapture folder, a subject or the calibration file is missing.
        ValueError: nothing to evaluate (no matching camera-sequence, or every one rejected).
    """
    from physiopose.evaluation import totalcapture as tc

    r = Path(root)
    if not r.is_dir():
        raise FileNotFoundError(f"TotalCapture folder not found: {r}")
    subjects = [str(x) for x in subjects]
    if not subjects:
        raise ValueError("no subject given")
    found = tc.find_sequences(r, subjects, sequences, cameras)
    if sequences is not None:
        missing = sorted(set(sequences) - {f[1] for f in found})
        if missing:
            raise ValueError(
                f"take(s) {', '.join(missing)} not found with landmarks and ground truth for "
                f"{', '.join(subjects)} in {r}"
            )
    if cameras is not None:
        missing_c = sorted(set(int(c) for c in cameras) - {f[2] for f in found})
        if missing_c:
            raise ValueError(f"camera(s) {', '.join(map(str, missing_c))} not found for {', '.join(subjects)} in {r}")
    if not found:
        raise ValueError(
            f"{r}: no camera-sequence with both BlazePose landmarks (blazeposeall/<S>/<take>/"
            f"blaze_<S>_<take>_cam<k>.npy) and ground truth (totalcapture_dataset/positions/<S>/<take>/"
            f"gt_skel_gbl_pos.txt) for {', '.join(subjects)}"
        )
    calib_file = r / "totalcapture_dataset" / "calibration_params.json"
    if not calib_file.is_file():
        raise FileNotFoundError(f"calibration file not found: {calib_file}")
    calib = tc.read_calibration(calib_file)

    seqs: list[SequenceInput] = []
    rejected: list[dict[str, Any]] = []
    excluded: list[dict[str, Any]] = []
    lags: dict[str, int] = {}
    for subject, take, cam_id, lm_file, gt_file in found:
        name = f"{subject}/{take}/cam{cam_id}"
        if cam_id not in calib:
            rejected.append(
                {
                    "name": name,
                    "subject": subject,
                    "sequence": take,
                    "camera": cam_id,
                    "median_reprojection_px": None,
                    "lag_frames": None,
                    "reason": f"camera {cam_id} is not in {calib_file.name}",
                }
            )
            continue
        cs = tc.load_camera_sequence(lm_file, gt_file, calib[cam_id], subject, take, cam_id)
        info = {
            "subject": subject,
            "sequence": take,
            "camera_id": cam_id,
            "landmarks": str(lm_file),
            "ground_truth": str(gt_file),
            "lag_frames": cs.lag,
            "lag_s": cs.lag / tc.FPS,
            "reprojection_px": cs.reprojection_px,
            "lag_errors_px": {str(k): v for k, v in cs.lag_errors_px.items()},
            "intrinsics": "calibrated" if intrinsics else "none (engine's default field of view)",
            "off_subject_frames": int(np.count_nonzero(cs.off_subject)),
            "off_subject_scored": bool(score_off_subject),
        }
        if not np.isfinite(cs.reprojection_px) or cs.reprojection_px > max_reprojection_px:
            rejected.append(
                {
                    "name": name,
                    "subject": subject,
                    "sequence": take,
                    "camera": cam_id,
                    "median_reprojection_px": cs.reprojection_px,
                    "lag_frames": cs.lag,
                    "reason": f"the calibration does not fit the landmarks: the ground truth reprojects "
                    f"{cs.reprojection_px:.0f} px (median) from BlazePose's 2D, above the "
                    f"{max_reprojection_px:g} px bound",
                }
            )
            continue
        lags[name] = cs.lag
        if info["off_subject_frames"]:
            excluded.append(
                {
                    "name": name,
                    "frames": info["off_subject_frames"],
                    "scored": bool(score_off_subject),
                    "reason": "BlazePose's landmarks are not on the subject: their median distance from the projected "
                    f"ground truth exceeds {tc.MAX_OFF_SUBJECT:g}x the subject's 2D size",
                }
            )
        seqs.append(
            SequenceInput(
                name=name,
                split="tuning" if take in TOTALCAPTURE_TUNING_SEQUENCES else "held-out",
                normalized=cs.normalized,
                world=cs.world,
                visibility=cs.visibility,
                fps=tc.FPS,
                camera=cs.calibration.camera if intrinsics else None,
                reference=cs.reference if score_off_subject else cs.scored_reference(),
                person=subject,
                info=info,
            )
        )
    if not seqs:
        raise ValueError(
            f"every camera-sequence was rejected ({len(rejected)}): "
            + "; ".join(f"{d['name']}: {d['reason']}" for d in rejected[:3])
        )
    ref_info = {
        "kind": "TotalCapture Vicon joint positions (gt_skel_gbl_pos.txt), inches -> metres, lab frame -> each "
        "camera's frame with its calibration (physiopose.evaluation.totalcapture)",
        "recording_dir": str(r),
        "note": "12 joints (TotalCapture's skeleton joint centres, not BlazePose's landmark definitions: part of "
        "every method's error is that definition gap); BlazePose lags the ground truth by a few frames, "
        "estimated per camera-sequence on BlazePose's raw 2D and applied to every method",
        "lag_frames": lags,  # scored camera-sequences; the rejected ones carry theirs in results["rejected"]
        "max_reprojection_px": max_reprojection_px,
        "intrinsics": "calibrated K per camera"
        if intrinsics
        else "none: camera=None (the engine's default field of view)",
    }
    conventions = {
        "splits": f"'tuning': TotalCapture takes {', '.join(TOTALCAPTURE_TUNING_SEQUENCES)} (every camera; "
        "physiopose.evaluation.core.TOTALCAPTURE_TUNING_SEQUENCES) that the engine may be tuned on; "
        "'held-out': every other take (confirmation)",
        "lag": f"reference[t] = ground truth[t - lag]; lag in 0..{tc.MAX_LAG} frames minimising the median "
        "distance between the projected ground truth and BlazePose's raw 2D landmarks over the 12 joints "
        "(per camera-sequence, the same lag for every method)",
        "rejected": f"camera-sequences whose median reprojection distance exceeds {max_reprojection_px:g} px are not "
        "scored (results.rejected)",
        "off_subject": "frames whose BlazePose joints lie, at their median, farther from the projected ground truth "
        f"than {tc.MAX_OFF_SUBJECT:g}x the subject's 2D size (its bounding-box diagonal) are "
        + ("scored all the same" if score_off_subject else "not scored, for every method (results.excluded_frames)"),
        "statistics": f"Wilcoxon tests on {TOTALCAPTURE_BLOCK_S:g} s block means, not single frames",
    }
    ev = evaluate_sequences(
        seqs,
        recording="TotalCapture " + ",".join(subjects),
        reference_info=ref_info,
        command=command,
        block_s=TOTALCAPTURE_BLOCK_S,
        conventions=conventions,
        extra={"dataset": "totalcapture", "rejected": rejected, "excluded_frames": excluded},
        on_sequence=_progress_printer(progress),
    )
    out = Path(outdir)
    write_results(ev, out)
    if report:
        from physiopose.evaluation.report import write_report

        write_report(ev, out)
    return ev
