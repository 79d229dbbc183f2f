"""``physiopose prior train`` and ``physiopose prior info``: a lab trains the posture prior on its own motion capture.

Usage::

    physiopose prior train trials/*.trc --mapping mapping.json -o prior.npz      # TRC/C3D/BVH/AMC/NPZ/CSV
    physiopose prior train cmu/*.amc --mapping cmu.json --units cm -o prior.npz  # CMU's ASF/AMC (ASF beside)
    physiopose prior train --totalcapture ~/data/Blaze2Cap --subjects S3,S4,S5 -o prior.npz
    physiopose prior info prior.npz
    physiopose run video.mp4 --prior prior.npz

Training needs PyTorch (``pip install torch``, the CPU build is enough); using the file does not. BlazePose's error
model comes from ``--error-model`` (a JSON of :class:`physiopose.prior.synthesis.ErrorModel`, e.g. the ``error_model``
entry that ``prior info --json`` prints for the shipped prior, fitted on BlazePose/TotalCapture pairs) or, by default,
the shipped prior's.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

prior_app = typer.Typer(help="The learnt posture prior: train one on your motion capture, inspect a file.")


@prior_app.command("train")
def train_command(
    mocap: Annotated[
        list[Path] | None,
        typer.Argument(help="Motion capture: .trc, .c3d, .bvh, .amc (its .asf beside it), .npz, .csv joint centres."),
    ] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="The prior file to write (.npz).")] = Path("prior.npz"),
    totalcapture: Annotated[
        Path | None, typer.Option("--totalcapture", help="A TotalCapture folder (Blaze2Cap layout) to train on.")
    ] = None,
    subjects: Annotated[str, typer.Option("--subjects", help="TotalCapture subjects, comma-separated.")] = "S3,S4,S5",
    mapping: Annotated[
        Path | None,
        typer.Option("--mapping", help="JSON {BlazePose landmark name: file joint name(s)} for the files."),
    ] = None,
    up: Annotated[str, typer.Option("--up", help="The files' vertical axis: y or z.")] = "y",
    units: Annotated[
        str, typer.Option("--units", help="Length unit of .bvh and .csv files (they do not record it): m, cm, mm.")
    ] = "m",
    fps: Annotated[float | None, typer.Option("--fps", help="Frame rate of .npz/.csv files without their own.")] = None,
    error_model: Annotated[
        Path | None, typer.Option("--error-model", help="BlazePose's error model (JSON); default: the shipped one's.")
    ] = None,
    hidden: Annotated[str, typer.Option("--hidden", help="Hidden layer widths.")] = "256,256,256",
    rounds: Annotated[int, typer.Option("--rounds", min=1, help="Rounds of fresh synthetic samples.")] = 10,
    samples: Annotated[int, typer.Option("--samples-per-round", min=1024, help="Samples per round.")] = 200_000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    mix_arms: Annotated[
        float, typer.Option("--mix-arms", min=0.0, max=1.0, help="Share of samples given another frame's arms.")
    ] = 0.5,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output file.")] = False,
) -> None:
    """Train a posture prior (needs PyTorch) on motion capture and write it as an .npz for --prior."""
    from physiopose.cli import cli_errors
    from physiopose.engine.posture_prior.model import load_prior

    from .mocap import read_mocap_file, read_totalcapture
    from .synthesis import ErrorModel
    from .training import TrainingOptions, train

    with cli_errors():
        if output.exists() and not overwrite:
            raise ValueError(f"{output} exists: pass --overwrite to replace it")
        if not mocap and totalcapture is None:
            raise ValueError("give motion-capture files or --totalcapture DIR")
        joint_map = None
        if mapping is not None:
            joint_map = json.loads(mapping.read_text(encoding="utf-8"))
            if not isinstance(joint_map, dict):
                raise ValueError(f"{mapping}: expected a JSON object {{BlazePose name: file name(s)}}")
        seqs = []
        if totalcapture is not None:
            names = [s.strip() for s in subjects.split(",") if s.strip()]
            seqs += read_totalcapture(totalcapture, names)
        for f in mocap or []:
            seq = read_mocap_file(f, joint_map, up=up, units=units)
            if fps is not None:
                seq.fps = float(fps)
            seqs.append(seq)
        if error_model is not None:
            em = ErrorModel.from_dict(json.loads(error_model.read_text(encoding="utf-8")))
        else:
            em = ErrorModel.from_dict(load_prior().meta["error_model"])
        options = TrainingOptions(
            hidden=tuple(int(h) for h in hidden.split(",")),
            rounds=rounds,
            samples_per_round=samples,
            seed=seed,
            mix_arms=mix_arms,
        )
        meta = {
            "training_data": [{"name": s.name, "frames": len(s.joints), "sha256": s.sha256} for s in seqs],
            "licence": "as the training data's",
            "command": "physiopose prior train",
        }
        prior = train([s.joints for s in seqs], [s.fps for s in seqs], em, options, meta, log=typer.echo)
        prior.save(output)
        typer.echo(f"wrote {output}: {sum(len(s.joints) for s in seqs)} frames of {len(seqs)} sequences")


@prior_app.command("info")
def info_command(
    path: Annotated[str, typer.Argument(help="A prior file, or 'default' for the shipped one.")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="Print the whole metadata as JSON.")] = False,
) -> None:
    """What a prior file holds: its network, its training data and licence, its validation figures."""
    from physiopose.cli import cli_errors
    from physiopose.engine.posture_prior.model import load_prior

    with cli_errors():
        prior = load_prior(path)
        if as_json:
            typer.echo(json.dumps(prior.meta, indent=1, sort_keys=True))
            return
        widths = [w.shape[1] for w in prior.weights[:-1]]
        layers = " → ".join(map(str, widths))
        typer.echo(f"{prior.source}: MLP {prior.n_features} → {layers} → 26, taps {prior.taps_s} s")
        typer.echo(f"licence: {prior.meta.get('licence', 'not stated')}")
        data = prior.meta.get("training_data", [])
        typer.echo(f"training data: {len(data)} sequences, {sum(d.get('frames', 0) for d in data)} frames")
        for split, fig in prior.meta.get("validation", {}).items():
            reading = "read as seen and mirrored" if fig.get("mirror") else "one reading per frame"
            typer.echo(
                f"validation ({split}, {fig['camera_sequences']} camera-sequences, {reading}): limb inclination error "
                f"{fig['prior_inclination_error_deg']}° (BlazePose's world landmarks "
                f"{fig['world_inclination_error_deg']}°)"
            )


def register(app: typer.Typer) -> None:
    """Add the ``prior`` command group to the physiopose app."""
    app.add_typer(prior_app, name="prior")
