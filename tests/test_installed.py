"""What a user who installed the package gets: the smoke set `.ci/run` runs on every supported interpreter.

`.ci/run` installs the built wheel (not ``-e``) into fresh virtual environments and runs the suite from a copy of
the repository without ``src/``, so these tests see only what the wheel carries: a file missing from its package
data fails here. With ``PHYSIOPOSE_TEST_INSTALLED=1`` (set by `.ci/run`) the package must be an installed one.
Each test runs the ``physiopose`` command itself, from an empty folder, as a user would.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

import physiopose
from physiopose import capture

PACKAGE = Path(physiopose.__file__).resolve().parent
INSTALLED = os.environ.get("PHYSIOPOSE_TEST_INSTALLED") == "1"


def _command() -> str:
    """The ``physiopose`` console script of this interpreter's environment."""
    exe = Path(sys.executable).parent / "physiopose"
    found = str(exe) if exe.is_file() else shutil.which("physiopose")
    if found is None:
        pytest.fail("no `physiopose` command beside this interpreter: is the package installed?")
    return found


def test_the_package_is_the_installed_one() -> None:
    if not INSTALLED:
        pytest.skip("PHYSIOPOSE_TEST_INSTALLED is not 1 (.ci/run sets it when it tests the installed wheel)")
    assert "site-packages" in PACKAGE.parts, PACKAGE
    assert not (PACKAGE.parents[1] / "pyproject.toml").exists()  # not a checkout's src/ folder


def test_package_data_is_complete() -> None:
    """The demo clip, the OpenSim model, the page's own files, the BlazePose bundles and the page's npm files."""
    for rel in ("data/demo.mp4", "service/static/index.html", "service/static/app.js", "service/static/style.css"):
        assert (PACKAGE / rel).is_file(), rel
    assert list((PACKAGE / "data" / "opensim").glob("*.osim")), "the OpenSim model is missing"
    assert capture.bundled_model("lite").is_file() and capture.bundled_model("full").is_file()
    from physiopose.service import page_assets as assets

    if INSTALLED:
        assert assets.asset_root() == assets.VENDOR  # the wheel's copy, not a checkout's node_modules
    assert assets.missing() == []
    for name in assets.FILES:
        assert assets.sha256_file(assets.asset_root() / name) == assets.SHA256[name], name


def test_run_on_the_demo_from_an_empty_folder(tmp_path: Path) -> None:
    """``physiopose run`` (and ``--opensim`` when the bindings are installed) on the bundled clip."""
    pytest.importorskip("mediapipe")
    pytest.importorskip("typer")
    args = [_command(), "run", "-o", str(tmp_path / "out"), "-q"]
    try:
        import opensim  # noqa: F401

        args.append("--opensim")
    except ImportError:
        pass
    cwd = tmp_path / "empty"
    cwd.mkdir()
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "out" / "summary.json").read_text(encoding="utf-8"))
    text = json.dumps(summary)
    assert "pose_landmarker_full.task" in text and "tasks.PoseLandmarker" in text
    for name in ("refined.trc", "angles.mot", "report.html", "landmarks.csv"):
        assert (tmp_path / "out" / name).is_file(), name
    if "--opensim" in args:
        assert list((tmp_path / "out" / "opensim").glob("*.osim")), "run --opensim wrote no scaled model"
    assert sorted(p.name for p in cwd.iterdir()) == []  # nothing written into the working folder


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def server(tmp_path: Path) -> Iterator[str]:
    """``physiopose serve`` on a free loopback port, one worker, a fresh SQLite file; stopped afterwards."""
    pytest.importorskip("fastapi")
    port = _free_port()
    cwd = tmp_path / "empty"
    cwd.mkdir()
    log = (tmp_path / "serve.log").open("w")
    cmd = [_command(), "serve", "--port", str(port), "--workers", "1", "--log-level", "warning"]
    cmd += ["--db", f"sqlite:///{tmp_path / 'service.sqlite3'}"]
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):  # at most 60 s (a cold start compiles nothing, but imports numba and the app)
            if proc.poll() is not None:
                pytest.fail(f"physiopose serve exited with {proc.returncode}: {(tmp_path / 'serve.log').read_text()}")
            try:
                with urllib.request.urlopen(url + "/healthz", timeout=2) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, ConnectionError):
                time.sleep(0.1)
        else:
            pytest.fail("physiopose serve did not answer /healthz within 60 s")
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_serve_answers_the_page_and_every_asset(server: str) -> None:
    from physiopose.service import page_assets as assets

    status, body = _get(server + "/")
    assert status == 200 and b"<html" in body.lower()
    for page_file in ("app.js", "style.css"):
        assert _get(f"{server}/web/{page_file}")[0] == 200, page_file
    for name in assets.FILES:
        route = name.replace("@mediapipe/pose/", "/vendor/pose/").replace("three/", "/vendor/three/", 1)
        status, body = _get(server + route)
        assert status == 200, route
        assert hashlib.sha256(body).hexdigest() == assets.SHA256[name], route
