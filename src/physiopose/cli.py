"""The ``physiopose`` command line (typer app).

Commands defined here: ``run``, ``refine``, ``extract``. Other modules add their own commands through
:func:`_register_optional_commands` at the end of this file (``evaluate`` from ``physiopose.evaluation.cli``,
``serve`` / ``keys`` from ``physiopose.service.cli``); each such module exposes ``register(app: typer.Typer)``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(
    name="physiopose",
    help="Physics-informed refinement of MediaPipe BlazePose landmarks into 3D posture and body angles.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version_callback(value: bool) -> None:
    if value:
        from physiopose import __version__

        typer.echo(f"physiopose {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """physiopose: video -> BlazePose -> physics-informed refinement -> posture, angles, files, pictures."""


def _fail(message: str, code: int = 1) -> "typer.Exit":
    """Print a one-line error on stderr and return an Exit to raise."""
    typer.echo(f"physiopose: error: {' '.join(str(message).split())}", err=True)
    return typer.Exit(code)


@app.command()
def run(
    video: Optional[Path] = typer.Argument(None, help="Video file (default: the bundled demo clip)."),
    outdir: Optional[Path] = typer.Option(None, "-o", "--outdir", help="Output folder (default runs/<video-stem>)."),
) -> None:
    """Run BlazePose on a video, refine, and write landmarks, angles, OpenSim files, overlay and report."""
    raise _fail("not implemented yet")


# --- commands from other modules (keep these lines; each module registers its own command) ---
_OPTIONAL_COMMAND_MODULES = (
    "physiopose.evaluation.cli",  # issue 4: `physiopose evaluate`
    "physiopose.service.cli",  # issue 5: `physiopose serve`, `physiopose keys`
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
