"""``python -m physiopose.service serve|keys ...``: the service commands without the main CLI."""

from __future__ import annotations

import typer

from physiopose.service.cli import register

app = typer.Typer(help="physiopose backend service", no_args_is_help=True, add_completion=False)
register(app)

if __name__ == "__main__":
    app()
