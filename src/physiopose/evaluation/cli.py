"""``physiopose evaluate``: registered on the main typer app by :func:`register` (called from physiopose.cli)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Any

import typer


def _fail(message: str, code: int = 1) -> typer.Exit:
    typer.echo(f"physiopose: error: {' '.join(str(message).split())}", err=True)
    return typer.Exit(code)


def _print_pooled(results: dict) -> None:
    """One block per pooled group (all / tuning / held-out), one line per method: readable with 30 sequences."""
    from physiopose.evaluation.core import METHOD_LABELS

    n_by = {
        g: sum(1 for v in results["sequences"] if g == "all" or results["splits"][v] == g) for g in results["summary"]
    }
    cols = ("MPJPE 3D", "XY", "angle", "p95", "<12°", "spikes", "bone var")
    typer.echo(
        "frames pooled per group; MPJPE mm, angle errors deg (mean, 95th percentile, share < 12 deg), "
        "spikes = frames, bone-length variance mm^2"
    )
    for g, per in results["summary"].items():
        frames = per["blazepose"]["n_frames"]
        typer.echo(f"{g} ({n_by[g]} sequences, {frames} frames)")
        typer.echo(f"  {'method':<18}" + "".join(f"{c:>10}" for c in cols))
        for m in results["methods"]:
            d = per[m]
            vals = (
                f"{d['mpjpe_3d_mm']['mean']:.1f}",
                f"{d['mpjpe_xy_mm']['mean']:.1f}",
                f"{d['angle_error_deg']['mean']:.2f}",
                f"{d['angle_error_p95_deg']:.1f}",
                f"{100 * d['share_below_12deg']:.1f}%",
                f"{d['spikes']['total']}",
                f"{d['bone_length_variance_mm2']['mean']:.0f}",
            )
            typer.echo(f"  {METHOD_LABELS[m]:<18}" + "".join(f"{v:>10}" for v in vals))
    rej = results.get("rejected") or []
    if rej:
        typer.echo(f"rejected ({len(rej)}, not scored):")
        for d in rej:
            typer.echo(f"  {d['name']}: {d['reason']}")
    exc = results.get("excluded_frames") or []
    if exc:
        scored = exc[0]["scored"]
        typer.echo(f"frames off the subject ({sum(d['frames'] for d in exc)}, {'scored' if scored else 'not scored'}):")
        for d in exc:
            typer.echo(f"  {d['name']}: {d['frames']} frames; {d['reason']}")


def _print_summary(results: dict) -> None:
    from physiopose.evaluation.core import METHOD_LABELS

    if "rejected" in results or len(results["sequences"]) > 4:
        _print_pooled(results)
        return
    views = results["sequences"]
    head = f"{'method':<18}" + "".join(f"{v + ' (' + results['views'][v]['split'] + ')':>24}" for v in views)
    head += f"{'mean of views':>20}"
    typer.echo("MPJPE 3D mm / XY mm / mean angle error deg")
    typer.echo(head)
    for m in results["methods"]:
        cells = []
        for v in views:
            d = results["views"][v]["methods"][m]
            cells.append(
                f"{d['mpjpe_3d_mm']['mean']:.1f}/{d['mpjpe_xy_mm']['mean']:.1f}/{d['angle_error_deg']['mean']:.1f}"
            )
        mv = results["mean_of_views"]["all"][m]
        typer.echo(
            f"{METHOD_LABELS[m]:<18}"
            + "".join(f"{c:>24}" for c in cells)
            + f"{mv['mpjpe_3d_mm']:.1f}/{mv['mpjpe_xy_mm']:.1f}/{mv['angle_error_mean_deg']:.1f}".rjust(20)
        )


def _print_opensim(res: dict) -> None:
    from physiopose.evaluation.opensim_angles import SOURCE_LABELS

    typer.echo("OpenSim coordinates vs the reference's, mean absolute difference (deg), mean of views:")
    mv = res["mean_of_views"]
    typer.echo(f"{'':<22}" + "".join(f"{SOURCE_LABELS.get(s, s):>18}" for s in res["sources"]))
    for c in (*res["coordinates"], "mean"):
        cells = ["–" if mv[s].get(c) is None else f"{mv[s][c]:.1f}" for s in res["sources"]]
        typer.echo(f"{c:<22}" + "".join(f"{x:>18}" for x in cells))


def _items(text: str | None) -> list[str] | None:
    """A comma-separated option as its non-empty items (None stays None)."""
    return None if text is None else [v.strip() for v in text.split(",") if v.strip()]


def _totalcapture_selection(
    subjects: str, sequences: str | None, cameras: str | None
) -> tuple[list[str], list[str] | None, list[int] | None]:
    """``--subjects``, ``--sequences`` and ``--cameras`` of ``--totalcapture`` checked and parsed."""
    tc_subjects, tc_sequences, tc_cameras = _items(subjects) or [], _items(sequences), None
    if not tc_subjects:
        raise _fail("--subjects needs at least one subject, e.g. --subjects S1", 2)
    if cameras is not None:
        try:
            tc_cameras = [int(c.removeprefix("cam")) for c in _items(cameras) or []]
        except ValueError:
            raise _fail(f"--cameras must be comma-separated camera numbers such as 1,2, got {cameras!r}", 2) from None
        if not tc_cameras:
            raise _fail("--cameras is empty", 2)
    if tc_sequences is not None and not tc_sequences:
        raise _fail("--sequences is empty", 2)
    return tc_subjects, tc_sequences, tc_cameras


def _read_mapping(path: Path) -> dict[str, Any]:
    """``--mapping``: a JSON object {BlazePose name: reference name or [names]}."""
    mp = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(mp, dict):
        raise _fail(f"{path}: the joint mapping must be a JSON object", 2)
    return mp


def evaluate(
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder for results.json, report.md, figures."),
    multiview: Path | None = typer.Option(
        None, "--multiview", help="Calibrated multi-view recording: <view>.mp4 videos + *.qca.txt or *.toml."
    ),
    reference: Path | None = typer.Option(
        None, "--reference", help="Reference file: .trc, .c3d, .csv, .npz (joint arrays or a multi-view reference)."
    ),
    totalcapture: Path | None = typer.Option(
        None,
        "--totalcapture",
        help="TotalCapture with BlazePose landmarks: the folder holding blazeposeall/ and "
        "totalcapture_dataset/ (the Blaze2Cap layout).",
    ),
    subjects: str = typer.Option("S1", "--subjects", help="With --totalcapture: comma-separated subjects."),
    sequences: str | None = typer.Option(
        None, "--sequences", help="With --totalcapture: comma-separated takes (e.g. acting3,freestyle1); default all."
    ),
    cameras: str | None = typer.Option(
        None, "--cameras", help="With --totalcapture: comma-separated camera numbers (e.g. 1,2); default all."
    ),
    no_intrinsics: bool = typer.Option(
        False,
        "--no-intrinsics",
        help="With --totalcapture: refine without the calibrated intrinsics (camera=None, "
        "the engine's default field of view).",
    ),
    score_off_subject: bool = typer.Option(
        False,
        "--score-off-subject",
        help="With --totalcapture: also score the frames whose BlazePose landmarks are not on the subject "
        "(counted and left out by default).",
    ),
    landmarks: Path | None = typer.Option(
        None,
        "--landmarks",
        help="With --reference: the video's BlazePose landmarks (.npz, .parquet, .csv, .json). "
        "With --multiview: folder of <view>.npz files to use instead of extracting.",
    ),
    mapping: Path | None = typer.Option(
        None, "--mapping", help="JSON joint mapping {BlazePose name: reference name or [names]}."
    ),
    view: str | None = typer.Option(
        None, "--view", help="View name in a multi-view reference / camera name in --extrinsics."
    ),
    time_offset: float | None = typer.Option(
        None,
        "--time-offset",
        help="t_reference = t_landmarks + OFFSET (s); default: estimated by cross-correlation "
        "(0 for a multi-view reference).",
    ),
    extrinsics: Path | None = typer.Option(
        None, "--extrinsics", help="Calibration (.qca.txt / .toml) with the camera's pose: lab -> camera frame."
    ),
    intrinsics: Path | None = typer.Option(
        None, "--intrinsics", help="Camera intrinsics (.json / .toml) for the refinement."
    ),
    tuning_views: str | None = typer.Option(
        None,
        "--tuning-views",
        help="Comma-separated views the engine was tuned on (labelled 'tuning'); default: "
        "cam01,cam03 for pose2sim recordings, none otherwise.",
    ),
    split: str = typer.Option("held-out", "--split", help="With --reference: 'tuning' or 'held-out'."),
    height_m: float | None = typer.Option(None, "--height", help="Person's height (m) for the refinement."),
    no_report: bool = typer.Option(False, "--no-report", help="Write results.json only."),
    opensim: bool = typer.Option(
        False,
        "--opensim",
        help="With --multiview: also OpenSim's joint angles (scaled model, inverse kinematics) "
        "from the reference, BlazePose and the refinement, compared (needs opensim).",
    ),
) -> None:
    """Evaluate BlazePose, baselines and the refinement against a reference; write results.json and a report."""
    command = "physiopose evaluate " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else None
    if sum(x is not None for x in (multiview, reference, totalcapture)) != 1:
        raise _fail(
            "give exactly one of --multiview DIR, --reference FILE (with --landmarks FILE) or --totalcapture DIR", 2
        )
    if split not in ("tuning", "held-out"):
        raise _fail(f"--split must be 'tuning' or 'held-out', got {split!r}", 2)
    from physiopose.evaluation.procedures import evaluate_multiview, evaluate_reference_file, evaluate_totalcapture

    if totalcapture is not None:
        tc_subjects, tc_sequences, tc_cameras = _totalcapture_selection(subjects, sequences, cameras)
    elif sequences is not None or cameras is not None or no_intrinsics or score_off_subject or subjects != "S1":
        raise _fail(
            "--subjects, --sequences, --cameras, --no-intrinsics and --score-off-subject go with --totalcapture", 2
        )

    if opensim and multiview is None:
        raise _fail("--opensim goes with --multiview", 2)
    tv = _items(tuning_views)
    try:
        if totalcapture is not None:
            ev = evaluate_totalcapture(
                totalcapture,
                outdir,
                subjects=tc_subjects,
                sequences=tc_sequences,
                cameras=tc_cameras,
                intrinsics=not no_intrinsics,
                score_off_subject=score_off_subject,
                report=not no_report,
                command=command,
                progress=True,
            )
        elif multiview is not None:
            ev = evaluate_multiview(
                multiview,
                outdir,
                landmarks_dir=landmarks,
                tuning_views=tv,
                height_m=height_m,
                report=not no_report,
                command=command,
                progress=True,
                opensim=opensim,
            )
        else:
            assert reference is not None  # exactly one of --multiview, --reference, --totalcapture (checked above)
            if landmarks is None:
                raise _fail("--reference needs --landmarks FILE", 2)
            ev = evaluate_reference_file(
                reference,
                landmarks,
                outdir,
                mapping=None if mapping is None else _read_mapping(mapping),
                view=view,
                time_offset_s=time_offset,
                extrinsics=extrinsics,
                camera_name=view,
                intrinsics=intrinsics,
                split=split,
                height_m=height_m,
                report=not no_report,
                command=command,
            )
    except (FileNotFoundError, ValueError, ImportError) as exc:
        raise _fail(str(exc)) from exc
    _print_summary(ev.results)
    if ev.results.get("opensim"):
        _print_opensim(ev.results["opensim"])
    typer.echo(f"wrote {Path(outdir) / 'results.json'}" + ("" if no_report else f" and {Path(outdir) / 'report.md'}"))


def register(app: typer.Typer) -> None:
    """Add the ``evaluate`` command to the physiopose app."""
    app.command("evaluate")(evaluate)
