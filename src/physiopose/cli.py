"""The ``physiopose`` command line (typer app).

Commands defined here: ``run``, ``refine``, ``extract``. Other modules add their own commands through
:func:`_register_optional_commands` at the end of this file (``evaluate`` from ``physiopose.evaluation.cli``,
``serve`` / ``keys`` from ``physiopose.service.cli``); each such module exposes ``register(app: typer.Typer)``.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

HELP_WIDTH = 120
"""Width of ``--help`` when stdout is not a terminal (piped into ``less``, a file, a test): rich would take 80
columns and cut long defaults (paths, URLs) with "…". A terminal keeps its own width; ``TERMINAL_WIDTH`` (typer's
setting) overrides both."""


def _help_width() -> None:
    import sys

    import typer.rich_utils as ru

    if os.environ.get("TERMINAL_WIDTH"):
        return
    try:
        tty = sys.stdout.isatty()
    except (AttributeError, ValueError):
        tty = False
    if not tty:
        ru.MAX_WIDTH = HELP_WIDTH


_help_width()

app = typer.Typer(
    name="physiopose",
    help="Physics-informed refinement of MediaPipe BlazePose landmarks into 3D posture and body angles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version_callback(value: bool) -> None:
    if value:
        import physiopose

        typer.echo(f"physiopose {physiopose.__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
    verbose: bool = typer.Option(False, "--verbose", help="Let MediaPipe's and OpenCV's native log lines through."),
) -> None:
    """physiopose: video -> BlazePose -> physics-informed refinement -> posture, angles, files, pictures."""
    if verbose:
        from physiopose import runner

        runner.VERBOSE_NATIVE_LOGS = True


def _fail(message: str, code: int = 1) -> typer.Exit:
    """Print a one-line error on stderr and return an Exit to raise."""
    typer.echo(f"physiopose: error: {' '.join(str(message).split())}", err=True)
    return typer.Exit(code)


# errors that are the user's input (or environment), reported as one line at the CLI boundary
USER_ERRORS: tuple[type[BaseException], ...] = (
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
    OSError,  # full disk, I/O error: the environment, not a bug
    ValueError,
    RuntimeError,
    ImportError,
)


@contextlib.contextmanager
def cli_errors() -> Iterator[None]:
    """Turn the expected exceptions (:data:`USER_ERRORS`) into a one-line message and exit code 1 (Ctrl-C: 130).

    ``PHYSIOPOSE_DEBUG=1`` lets them through with their traceback. Every command runs inside it (the commands
    that other modules register too)."""
    if os.environ.get("PHYSIOPOSE_DEBUG"):
        yield
        return
    try:
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # degenerate input: the error message says it
            yield
    except KeyboardInterrupt:
        raise _fail("interrupted", 130) from None
    except USER_ERRORS as exc:
        msg = str(exc) or type(exc).__name__
        if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
            msg = f"{msg}: {exc.filename}"
        raise _fail(msg) from None


# ---------------------------------------------------------------------------------------------------------------
# shared options
# ---------------------------------------------------------------------------------------------------------------
OutdirOpt = Annotated[
    Path | None,
    typer.Option(
        "-o",
        "--outdir",
        help="Output folder (default: runs/<input-stem>, or runs/<input-stem>-<8 hex> when that folder holds "
        "another input's run).",
        file_okay=False,
    ),
]
RotateOpt = Annotated[
    int,
    typer.Option(
        "--rotate",
        help="Turn the frames 0, 90, 180 or 270 degrees clockwise after the video's rotation tag (for a recording "
        "that a player also shows sideways).",
    ),
]
AllPeopleOpt = Annotated[
    bool,
    typer.Option(
        "--all-people",
        help="Refine every person separately into OUTDIR/person-<id>/ (own bone ratios, full outputs), with a "
        "top-level summary.json listing them.",
    ),
]
IntrinsicsOpt = Annotated[
    Path | None,
    typer.Option(
        "--intrinsics",
        help="Camera intrinsics: JSON {K, width, height}, an OpenCV/Pose2Sim calibration TOML or a Qualisys .qca.txt.",
    ),
]
CameraNameOpt = Annotated[
    str | None,
    typer.Option(
        "--camera-name",
        help="Which camera of a multi-camera TOML or Qualisys .qca.txt file, e.g. cam01 (default: the first).",
    ),
]
HfovOpt = Annotated[
    float | None,
    typer.Option(
        "--hfov", help="Horizontal field of view in degrees (default without --intrinsics: 65° across the long side)."
    ),
]
HeightOpt = Annotated[float | None, typer.Option("--height-m", help="The person's height in metres (metric output).")]
ParticipantOpt = Annotated[
    str | None,
    typer.Option("--participant", help="Participant id: bone ratios are read from and stored under this id."),
]
BoneRatiosOpt = Annotated[
    Path | None,
    typer.Option(
        "--bone-ratios", help="Bone-ratio file (JSON): read at start if present, updated at the end.", dir_okay=False
    ),
]
OverwriteOpt = Annotated[
    bool,
    typer.Option("--overwrite", help="Replace the files of an earlier run in the output folder (refused without it)."),
]
PersonOpt = Annotated[
    str | None,
    typer.Option(
        "--person",
        help="Whom to measure when the tracked person changes: an id from the warning/summary.json (0, 1, …), "
        "largest, longest, center, or X,Y (image fractions: the person whose hip is nearest).",
    ),
]
FramesOpt = Annotated[
    str | None,
    typer.Option("--frames", help="Only frames A:B (0-based, B exclusive; the other rows stay, without a person)."),
]
NoPeopleScanOpt = Annotated[
    bool,
    typer.Option(
        "--no-people-scan",
        help="Do not look for several people in view (the multi-person landmarker on every 3rd frame or so).",
    ),
]
PriorOpt = Annotated[
    str,
    typer.Option(
        "--prior",
        help="Posture prior: 'default' (the shipped one, trained on research-only motion capture), 'none' (the "
        "engine without it), or a .npz of `physiopose prior train`.",
    ),
]
NoOverlayOpt = Annotated[bool, typer.Option("--no-overlay", help="Do not write overlay.mp4.")]
NoReportOpt = Annotated[bool, typer.Option("--no-report", help="Do not write report.html.")]
PdfOpt = Annotated[
    bool,
    typer.Option(
        "--pdf",
        help="Also write report.pdf, the printable session report (participant, quality, range of motion, plots, "
        "angle definitions); `physiopose report RUN_DIR --pdf` writes it for an earlier run.",
    ),
]
AllowTruncatedOpt = Annotated[
    bool,
    typer.Option(
        "--allow-truncated",
        help="Go on (with a warning) when fewer frames decode than the video declares (a damaged file); "
        "refused without it.",
    ),
]
MaxFramesOpt = Annotated[int | None, typer.Option("--max-frames", min=1, help="Process only the first N frames.")]
ModelOpt = Annotated[
    str | None,
    typer.Option(
        "--model",
        help="BlazePose model: lite, full or heavy (the .task bundles shipped with physiopose), or the path of "
        "a MediaPipe .task file (Tasks API); default: full.",
    ),
]
QuietOpt = Annotated[bool, typer.Option("-q", "--quiet", help="No summary table (the output folder is still printed).")]
OpenSimOpt = Annotated[
    bool,
    typer.Option(
        "--opensim",
        help="Then scale an OpenSim model to the person and run inverse kinematics (as `physiopose "
        "opensim OUTDIR`; needs the opensim package).",
    ),
]
MassOpt = Annotated[
    float | None,
    typer.Option(
        "--mass-kg", help="The person's mass in kg, for the scaled OpenSim model (default: the generic model's)."
    ),
]
FacingOpt = Annotated[
    str,
    typer.Option(
        "--facing",
        help="OpenSim heading: 'median' turns the person's median heading to +X (pelvis rotation about 0); "
        "'camera' turns a person facing the camera to +X.",
    ),
]


def echo_note(message: str | None) -> None:
    """One line on stderr about something the run decided for the user (printed with -q too)."""
    if message:
        typer.echo(f"physiopose: note: {' '.join(str(message).split())}", err=True)


def echo_warning(message: str) -> None:
    """One warning line on stderr (printed with -q too)."""
    typer.echo(f"physiopose: warning: {' '.join(str(message).split())}", err=True)


def run_log():
    """A :class:`physiopose.runner.RunLog` that prints each note and warning as it comes (they also go into the
    run's summary.json and report)."""
    from physiopose import runner

    return runner.RunLog(lambda kind, line: echo_warning(line) if kind == "warning" else echo_note(line))


def prior_config(prior: str):
    """``--prior`` → the refinement configuration using it (:func:`physiopose.runner.prior_config`)."""
    from physiopose import runner

    return runner.prior_config(prior)


def _print_summary(summary: dict, outdir: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    s = summary["summary"]
    tim = summary.get("timings", {})
    console = Console()
    t = Table(title=f"physiopose — {Path(str(summary['input']['path'])).name}", title_justify="left")
    t.add_column("")
    t.add_column("value", justify="right")
    t.add_row("frames", f"{s['frames']}")
    t.add_row("frames with a person", f"{s['frames_with_person']} ({100 * s['detection_rate']:.1f} %)")
    t.add_row("frame rate used", f"{summary['input']['fps_used']:.3f} /s ({summary['input']['fps_source']})")
    t.add_row("camera", f"{summary['camera']['source']}, hfov {summary['camera']['hfov_deg']:.1f}°")
    v = s["bone_length_variance_mm2"]
    t.add_row(
        "bone-length variance (mean, mm²)",
        f"BlazePose {v['blazepose']['mean']:.0f} → refined {v['refined']['mean']:.0f}",
    )
    for key, label in (("blazepose_fps", "BlazePose speed"), ("refinement_fps", "refinement speed")):
        if tim.get(key):
            t.add_row(label, f"{tim[key]:.1f} frames/s")
    if tim.get("compile_s"):
        t.add_row("one-time compilation (numba)", f"{tim['compile_s']:.1f} s (not in the speed)")
    people = summary.get("people", {})
    if len(people.get("segments", [])) > 1:
        chosen = people.get("selection", {}).get("person_id")
        t.add_row(
            "people in turn",
            f"{len(people['segments'])}" + (f", person {chosen} measured" if chosen is not None else ", each apart"),
        )
    console.print(t)
    a = Table(title="mean body angles (degrees)", title_justify="left")
    a.add_column("angle")
    a.add_column("BlazePose", justify="right")
    a.add_column("refined", justify="right")
    ma = s["mean_angles_deg"]
    for name in ma["refined"]:
        b, r = ma["blazepose"][name], ma["refined"][name]
        a.add_row(name.replace("_", " "), "–" if b is None else f"{b:.1f}", "–" if r is None else f"{r:.1f}")
    console.print(a)
    console.print(f"outputs in {outdir}/: " + ", ".join(summary["outputs"]["files"]))


def print_outcome(outcome, quiet: bool) -> None:
    """What `run`/`refine` print once the folder is in place: the summary tables (each person's with
    --all-people) or, with -q, only the line naming the folder and its files."""
    for folder, summary in outcome.people:
        if not quiet:
            _print_summary(summary, folder)
    if outcome.people or quiet:
        typer.echo(f"outputs in {outcome.outdir}/: " + ", ".join(outcome.summary["outputs"]["files"]))
    else:
        _print_summary(outcome.summary, outcome.outdir)


def _print_opensim_summary(res) -> None:
    from rich.console import Console
    from rich.table import Table

    i = res.info
    sc = i["scaling"]
    t = Table(title=f"OpenSim {i['opensim_version']} — {res.outdir}", title_justify="left")
    t.add_column("")
    t.add_column("value", justify="right")
    h = i.get("height_m")
    t.add_row(
        "scaled model",
        f"{'–' if h is None else f'{h:.2f} m'}, {i['mass_kg']:.1f} kg "
        f"(summed fixed bones {sc['summed_fixed_bones_m']:.3f} m)",
    )
    t.add_row("heading turned to +X", f"{i['heading_deg']:.0f}° (facing: {i['facing']})")
    t.add_row(
        "inverse kinematics", f"{i['frames_solved']} frames in {i['ik_s']:.1f} s: {i['ik_ms_per_frame']:.1f} ms/frame"
    )
    rb, ra, mx = i["marker_error_rms_body_m"], i["marker_error_rms_m"], i["marker_error_max_m"]
    if ra["mean"] is not None:
        t.add_row(
            "marker error RMS, mean over frames", f"body {100 * rb['mean']:.1f} cm, all 25 {100 * ra['mean']:.1f} cm"
        )
        t.add_row("marker error max, median / worst frame", f"{100 * mx['median']:.1f} / {100 * mx['max']:.1f} cm")
    for name, a in i.get("angle_agreement", {}).items():
        if "knee" in name or "elbow" in name:
            t.add_row(
                f"{a['opensim']} vs {name.replace('_', ' ')}",
                f"mean |diff| {a['mean_abs_diff_deg']:.1f}°, r {a['correlation']:.2f}"
                if a["correlation"] is not None
                else f"mean |diff| {a['mean_abs_diff_deg']:.1f}°",
            )
    Console().print(t)


# ---------------------------------------------------------------------------------------------------------------
# commands
# ---------------------------------------------------------------------------------------------------------------
@app.command()
def run(
    video: Annotated[Path | None, typer.Argument(help="Video file (default: the bundled demo clip).")] = None,
    outdir: OutdirOpt = None,
    intrinsics: IntrinsicsOpt = None,
    camera_name: CameraNameOpt = None,
    hfov: HfovOpt = None,
    height_m: HeightOpt = None,
    participant: ParticipantOpt = None,
    bone_ratios: BoneRatiosOpt = None,
    model: ModelOpt = None,
    webcam: Annotated[
        int | None,
        typer.Option(
            "--webcam",
            min=0,
            help="Camera index: live BlazePose + refinement (window when a display exists; "
            "q or Ctrl-C stops), then the files as for a video.",
        ),
    ] = None,
    max_frames: MaxFramesOpt = None,
    no_overlay: NoOverlayOpt = False,
    no_report: NoReportOpt = False,
    no_people_scan: NoPeopleScanOpt = False,
    quiet: QuietOpt = False,
    overwrite: OverwriteOpt = False,
    person: PersonOpt = None,
    frames: FramesOpt = None,
    opensim: OpenSimOpt = False,
    mass_kg: MassOpt = None,
    facing: FacingOpt = "median",
    rotate: RotateOpt = 0,
    all_people: AllPeopleOpt = False,
    prior: PriorOpt = "default",
    pdf: PdfOpt = False,
    allow_truncated: AllowTruncatedOpt = False,
) -> None:
    """BlazePose on a video, refinement, and every output file: landmarks, angles, bones, OpenSim TRC/MOT,
    summary.json, overlay.mp4 and report.html (with --opensim also a scaled model and inverse kinematics)."""

    from physiopose import runner

    with cli_errors():
        options = runner.RunOptions(
            video=video,
            webcam=webcam,
            outdir=outdir,
            intrinsics=intrinsics,
            camera_name=camera_name,
            hfov=hfov,
            height_m=height_m,
            participant=participant,
            bone_ratios=bone_ratios,
            model=model,
            max_frames=max_frames,
            overlay=not no_overlay,
            report=not no_report,
            pdf=pdf,
            people_scan=not no_people_scan,
            overwrite=overwrite,
            person=person,
            frames=frames,
            all_people=all_people,
            rotate=rotate,
            prior=prior,
            allow_truncated=allow_truncated,
            opensim=opensim,
            mass_kg=mass_kg,
            facing=facing,
        )
        outcome = runner.run_video(options, run_log(), on_written=lambda done: print_outcome(done, quiet))
        if outcome.opensim is not None and not quiet:
            _print_opensim_summary(outcome.opensim)


@app.command()
def refine(
    landmarks: Annotated[
        Path, typer.Argument(help="Landmark file: .parquet/.csv long table or MediaPipe-style .json.")
    ],
    outdir: OutdirOpt = None,
    video: Annotated[
        Path | None, typer.Option("--video", help="The video the landmarks come from, to draw overlay.mp4.")
    ] = None,
    intrinsics: IntrinsicsOpt = None,
    camera_name: CameraNameOpt = None,
    hfov: HfovOpt = None,
    height_m: HeightOpt = None,
    participant: ParticipantOpt = None,
    bone_ratios: BoneRatiosOpt = None,
    no_report: NoReportOpt = False,
    quiet: QuietOpt = False,
    overwrite: OverwriteOpt = False,
    person: PersonOpt = None,
    frames: FramesOpt = None,
    opensim: OpenSimOpt = False,
    mass_kg: MassOpt = None,
    facing: FacingOpt = "median",
    all_people: AllPeopleOpt = False,
    prior: PriorOpt = "default",
    pdf: PdfOpt = False,
) -> None:
    """Refine landmarks from a file (no video needed) and write the same outputs as `run`."""

    from physiopose import runner

    with cli_errors():
        options = runner.RunOptions(
            landmarks=landmarks,
            video=video,
            outdir=outdir,
            intrinsics=intrinsics,
            camera_name=camera_name,
            hfov=hfov,
            height_m=height_m,
            participant=participant,
            bone_ratios=bone_ratios,
            report=not no_report,
            pdf=pdf,
            overwrite=overwrite,
            person=person,
            frames=frames,
            all_people=all_people,
            prior=prior,
            opensim=opensim,
            mass_kg=mass_kg,
            facing=facing,
        )
        outcome = runner.refine_file(options, run_log(), on_written=lambda done: print_outcome(done, quiet))
        if outcome.opensim is not None and not quiet:
            _print_opensim_summary(outcome.opensim)


@app.command()
def extract(
    video: Annotated[Path, typer.Argument(help="Video file.")],
    output: Annotated[
        Path, typer.Option("-o", "--output", help="Landmark file to write (.parquet, .csv or .json).", dir_okay=False)
    ],
    model: ModelOpt = None,
    max_frames: MaxFramesOpt = None,
    rotate: RotateOpt = 0,
    allow_truncated: AllowTruncatedOpt = False,
) -> None:
    """BlazePose only: write the video's landmarks (normalized and world) to a landmark file."""
    from physiopose import runner

    with cli_errors():
        data = runner.extract_file(
            video,
            output,
            model=model,
            max_frames=max_frames,
            rotate=rotate,
            allow_truncated=allow_truncated,
            log=run_log(),
        )
        typer.echo(
            f"{output}: {data.n_frames} frames, person in {int(data.detected.sum())} "
            f"({100 * data.detected.mean():.1f} %), model {data.model}, "
            f"{data.n_frames / data.elapsed_s:.1f} frames/s",
            err=True,
        )


@app.command("people")
def people_command(
    video: Annotated[Path, typer.Argument(help="Video file.")],
    max_frames: MaxFramesOpt = None,
    output: Annotated[
        Path | None,
        typer.Option(
            "-o",
            "--output",
            help="Also write the tracks: FILE.json (data) or FILE.html (a page with a thumbnail of each person).",
            dir_okay=False,
        ),
    ] = None,
    rotate: RotateOpt = 0,
) -> None:
    """Every person in view (MediaPipe's multi-person pose landmarker, identities kept from frame to frame): one
    line per person with id, frame range, frames seen, mean hip position and box, for `run --person`."""
    from physiopose import runner

    with cli_errors():
        found = runner.people_file(video, output, max_frames=max_frames, rotate=rotate, log=run_log())
        for t in found.tracks:
            x0, y0, x1, y1 = t.box
            typer.echo(
                f"person {t.id}: frames {t.frames_text} ({t.frames_with_person} seen), hip at x,y "
                f"{t.hip[0]:.2f},{t.hip[1]:.2f}, box {x0:.2f},{y0:.2f}-{x1:.2f},{y1:.2f}"
            )
        together = found.to_dict()["several_in_view_frames"]
        if together:
            typer.echo("several in view at once: frames " + ", ".join(f"{a}-{b}" for a, b in together))


@app.command("opensim")
def opensim_command(
    run_dir: Annotated[Path, typer.Argument(help="A run folder written by `physiopose run` or `refine`.")],
    height_m: HeightOpt = None,
    mass_kg: MassOpt = None,
    facing: FacingOpt = "median",
    no_report: Annotated[bool, typer.Option("--no-report", help="Leave the run's report.html as it is.")] = False,
    quiet: QuietOpt = False,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an earlier RUN_DIR/opensim/ (refused without it).")
    ] = False,
) -> None:
    """Scale an OpenSim model to the person of a run folder and run inverse kinematics on its refined landmarks:
    writes RUN_DIR/opensim/ (scaled .osim, IK .mot in degrees, marker errors, setups) for the OpenSim GUI."""
    from physiopose import runner

    with cli_errors():
        runner.check_opensim_options(True, mass_kg, facing)
        from physiopose.opensim import check_output_dir, import_opensim

        import_opensim()
        check_output_dir(run_dir, overwrite)  # before any work, as `run` checks its folder
        res = runner.opensim_step(
            run_dir, height_m=height_m, mass_kg=mass_kg, facing=facing, report=not no_report, overwrite=overwrite
        )
        if not quiet:
            _print_opensim_summary(res)


@app.command("report")
def report_command(
    run_dir: Annotated[Path, typer.Argument(help="A run folder written by `physiopose run` or `refine`.")],
    pdf: Annotated[
        bool, typer.Option("--pdf", help="Write RUN_DIR/report.pdf from the run's summary.json and angles.csv.")
    ] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing report.pdf.")] = False,
) -> None:
    """The printable session report of an earlier run (report.pdf: participant, how far to trust it, range of
    motion and repetitions, left/right, the angle plots, the angle definitions)."""
    from physiopose.clinical_report import write_run_pdf

    with cli_errors():
        if not pdf:
            raise ValueError("give --pdf (report.html is written by `run` and `refine` themselves)")
        typer.echo(f"{write_run_pdf(run_dir, overwrite=overwrite)}")


# --- commands from other modules (keep these lines; each module registers its own command) ---
_OPTIONAL_COMMAND_MODULES = (
    "physiopose.evaluation.cli",  # issue 4: `physiopose evaluate`
    "physiopose.service.cli",  # issue 5: `physiopose serve`, `physiopose keys`
    "physiopose.batch",  # issue 11: `physiopose batch` (Dask)
    "physiopose.prior.cli",  # issue 20: `physiopose prior train|info`
)


def _register_optional_commands(app: typer.Typer) -> None:
    """Let optional modules add commands: each module has ``register(app)``; a module that is not installed
    (ImportError of that module itself) is skipped, any other error propagates."""
    import importlib

    for modname in _OPTIONAL_COMMAND_MODULES:
        try:
            mod = importlib.import_module(modname)
        except ImportError as exc:
            missing = getattr(exc, "name", None) or ""
            if missing and (modname == missing or modname.startswith(missing + ".")):
                continue  # the optional module (or its package) is absent
            raise
        mod.register(app)


_register_optional_commands(app)


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
