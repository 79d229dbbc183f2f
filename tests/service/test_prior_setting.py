"""`physiopose serve --prior`: the posture prior every stream and refine job of a server uses."""

from __future__ import annotations

from typer.testing import CliRunner

from physiopose.cli import app
from physiopose.service.settings import ServiceSettings


def test_prior_comes_from_the_environment(monkeypatch):
    assert ServiceSettings.from_env().prior == "default"
    monkeypatch.setenv("PHYSIOPOSE_PRIOR", "none")
    assert ServiceSettings.from_env().prior == "none"


def test_serve_refuses_a_bad_prior_file_before_starting(tmp_path, monkeypatch):
    monkeypatch.delenv("PHYSIOPOSE_PRIOR", raising=False)
    bad = tmp_path / "prior.npz"
    bad.write_text("not a prior")
    r = CliRunner().invoke(app, ["serve", "--prior", str(bad), "--db", f"sqlite:///{tmp_path / 'db.sqlite3'}"])
    assert r.exit_code != 0
    assert "not a posture-prior file" in r.output
