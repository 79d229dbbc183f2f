"""``physiopose evaluate``: registered on the main typer app by :func:`register` (called from physiopose.cli)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer


def _fail(message: str, code: int = 1) -> typer.Exit:
    typer.echo(f"physiopose: error: {' '.join(str(message).split())}", err=True)
    return typer.Exit(code)


def _print_summary(results: dict) -> None:
    from physiopose.evaluation.core import METHOD_LABELS

    views = results["sequences"]
    head = f"{'method':<18}" + "".join(f"{v + ' (' + results['views'][v]['split'] + ')':>24}" for v in views)
    head += f"{'mean of views':>20}"
    typer.echo("MPJPE 3D mm / XY mm / mean angle error deg")
    typer.echo(head)
    for m in results["methods"]:
        cells = []
        for v in views:
            d = results["views"][v]["methods"][m]
            cells.append(f"{d['mpjpe_3d_mm']['mean']:.1f}/{d['mpjpe_xy_mm']['mean']:.1f}/"
                         f"{d['angle_error_deg']['mean']:.1f}")
        mv = results["mean_of_views"]["all"][m]
        typer.echo(f"{METHOD_LABELS[m]:<18}" + "".join(f"{c:>24}" for c in cells)
                   + f"{mv['mpjpe_3d_mm']:.1f}/{mv['mpjpe_xy_mm']:.1f}/{mv['angle_error_mean_deg']:.1f}".rjust(20))


def evaluate(
    outdir: Path = typer.Option(..., "-o", "--outdir", help="Output folder for results.json, report.md, figures."),
    multiview: Optional[Path] = typer.Option(
        None, "--multiview", help="Calibrated multi-view recording: <view>.mp4 videos + *.qca.txt or *.toml."),
    reference: Optional[Path] = typer.Option(
        None, "--reference", help="Reference file: .trc, .c3d, .csv, .npz (joint arrays or a multi-view reference)."),
    landmarks: Optional[Path] = typer.Option(
        None, "--landmarks", help="With --reference: the video's BlazePose landmarks (.npz, .parquet, .csv, .json). "
                                  "With --multiview: folder of <view>.npz files to use instead of extracting."),
    mapping: Optional[Path] = typer.Option(
        None, "--mapping", help="JSON joint mapping {BlazePose name: reference name or [names]}."),
    view: Optional[str] = typer.Option(
        None, "--view", help="View name in a multi-view reference / camera name in --extrinsics."),
    time_offset: Optional[float] = typer.Option(
        None, "--time-offset", help="t_reference = t_landmarks + OFFSET (s); default: estimated by cross-correlation "
                                    "(0 for a multi-view reference)."),
    extrinsics: Optional[Path] = typer.Option(
        None, "--extrinsics", help="Calibration (.qca.txt / .toml) with the camera's pose: lab -> camera frame."),
    intrinsics: Optional[Path] = typer.Option(
        None, "--intrinsics", help="Camera intrinsics (.json / .toml) for the refinement."),
    tuning_views: Optional[str] = typer.Option(
        None, "--tuning-views", help="Comma-separated views the engine was tuned on (labelled 'tuning'); default: "
                                     "cam01,cam03 for pose2sim recordings, none otherwise."),
    split: str = typer.Option("held-out", "--split", help="With --reference: 'tuning' or 'held-out'."),
    height_m: Optional[float] = typer.Option(None, "--height", help="Person's height (m) for the refinement."),
    no_report: bool = typer.Option(False, "--no-report", help="Write results.json only."),
) -> None:
    """Evaluate BlazePose, baselines and the refinement against a reference; write results.json and a report."""
    command = "physiopose evaluate " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else None
    if (multiview is None) == (reference is None):
        raise _fail("give exactly one of --multiview DIR or --reference FILE (with --landmarks FILE)", 2)
    if split not in ("tuning", "held-out"):
        raise _fail(f"--split must be 'tuning' or 'held-out', got {split!r}", 2)
    from physiopose.evaluation.runners import evaluate_multiview, evaluate_reference_file

    tv = None if tuning_views is None else [v.strip() for v in tuning_views.split(",") if v.strip()]
    try:
        if multiview is not None:
            ev = evaluate_multiview(multiview, outdir, landmarks_dir=landmarks, tuning_views=tv, height_m=height_m,
                                    report=not no_report, command=command, progress=True)
        else:
            if landmarks is None:
                raise _fail("--reference needs --landmarks FILE", 2)
            mp = None
            if mapping is not None:
                mp = json.loads(mapping.read_text(encoding="utf-8"))
                if not isinstance(mp, dict):
                    raise _fail(f"{mapping}: the joint mapping must be a JSON object", 2)
            ev = evaluate_reference_file(reference, landmarks, outdir, mapping=mp, view=view,
                                         time_offset_s=time_offset, extrinsics=extrinsics, camera_name=view,
                                         intrinsics=intrinsics, split=split, height_m=height_m,
                                         report=not no_report, command=command)
    except (FileNotFoundError, ValueError, ImportError) as exc:
        raise _fail(str(exc)) from exc
    _print_summary(ev.results)
    typer.echo(f"wrote {Path(outdir) / 'results.json'}" + ("" if no_report else f" and {Path(outdir) / 'report.md'}"))


def register(app: typer.Typer) -> None:
    """Add the ``evaluate`` command to the physiopose app."""
    app.command("evaluate")(evaluate)
