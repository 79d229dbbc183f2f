"""physiopose's public API is imported on first use (physiopose._exports): the service's supervisor and the CLI
do not load the engine (issue 10: the supervisor held 200 MiB, the 1.5 GiB limit was exceeded by 50 MiB)."""

from __future__ import annotations

import subprocess
import sys

import pytest

import physiopose
import physiopose.evaluation


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    )
    return set(out.stdout.split())


def test_the_supervisors_imports_and_migrations_load_no_engine(tmp_path):
    db = tmp_path / "s.sqlite3"
    loaded = _modules_after(
        "import physiopose.service.cli, uvicorn\n"
        "from physiopose.service.migrate import upgrade\n"
        f"upgrade('sqlite:///{db}')"
    )
    assert db.exists()  # the migrations ran
    assert not {"numba", "numpy", "scipy", "physiopose.engine.pipeline"} & loaded


def test_the_cli_starts_without_the_engine_or_scipy():
    loaded = _modules_after("import physiopose.cli")
    assert "physiopose.cli" in loaded and not {"numba", "scipy", "physiopose.engine.pipeline"} & loaded


def test_public_names_resolve_on_first_use():
    from physiopose.engine.pipeline import Refiner

    assert physiopose.Refiner is Refiner
    assert {"Refiner", "refine_sequence", "Camera", "__version__"} <= set(dir(physiopose))
    assert physiopose.evaluation.METHODS["blazepose"]
    with pytest.raises(AttributeError, match="module 'physiopose' has no attribute 'nope'"):
        physiopose.nope  # noqa: B018
