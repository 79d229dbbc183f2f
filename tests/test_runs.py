"""Runs that never mix or lose results, and inputs checked before any work (issue 9): `physiopose run/refine`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe")
cv2 = pytest.importorskip("cv2")
typer_testing = pytest.importorskip("typer.testing")

from physiopose import cli, runner  # noqa: E402
from physiopose import io as pio  # noqa: E402

DEMO = runner.bundled_demo()
QCA = Path("/work/shared/data/pose2sim-single/Calib.qca.txt")
CliRunner = typer_testing.CliRunner


def invoke(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args], catch_exceptions=False)


def _error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("physiopose: error: "), lines[0]
    return lines[0]


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _staging_left(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if p.name.startswith(runner.STAGING_PREFIX)]


@pytest.fixture(scope="module")
def landmarks(tmp_path_factory) -> Path:
    """BlazePose landmarks of the bundled demo's first 30 frames (640x360)."""
    lm = tmp_path_factory.mktemp("lm") / "demo30.parquet"
    res = invoke("extract", DEMO, "-o", lm, "--max-frames", "30")
    assert res.exit_code == 0, res.output
    return lm


@pytest.fixture(scope="module")
def portrait_landmarks(landmarks, tmp_path_factory) -> Path:
    """The same landmarks declared as coming from a 1080x1920 video (Pose2Sim's cam01 size)."""
    seq = pio.read_landmarks(landmarks)
    out = tmp_path_factory.mktemp("lm") / "portrait.parquet"
    pio.write_landmarks(out, seq, width=1080, height=1920, fps=30.0)
    return out


@pytest.fixture
def no_blazepose(monkeypatch):
    """Make BlazePose fail loudly: a test using this checks that an input is refused before it runs."""

    def fail(*args, **kwargs):
        raise AssertionError("BlazePose ran before the inputs were checked")

    monkeypatch.setattr(runner, "extract_video", fail)


def _still_png(tmp_path: Path, name: str) -> Path:
    frame = np.full((120, 160, 3), 90, np.uint8)
    ok, buf = cv2.imencode(".png", frame)
    assert ok
    path = tmp_path / name
    path.write_bytes(buf.tobytes())
    return path


# --------------------------------------------------------------------------------------------------------------
# one run per folder
# --------------------------------------------------------------------------------------------------------------
def test_second_run_into_same_folder_is_refused(landmarks, tmp_path):
    out = tmp_path / "out"
    assert invoke("refine", landmarks, "-o", out, "--no-report", "-q").exit_code == 0
    before = _files(out)
    res = invoke("refine", landmarks, "-o", out, "--no-report", "-q")
    assert res.exit_code == 1
    assert "--overwrite" in _error_line(res)
    assert _files(out) == before


def test_overwrite_removes_previous_files(landmarks, tmp_path):
    out = tmp_path / "out"
    assert invoke("refine", landmarks, "-o", out, "-q").exit_code == 0
    assert (out / "report.html").is_file()
    res = invoke("refine", landmarks, "-o", out, "--no-report", "-q", "--overwrite")
    assert res.exit_code == 0, res.output
    assert not (out / "report.html").exists()  # no stale file of the previous run
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(p.name for p in out.iterdir()) == sorted(summary["outputs"]["files"])
    assert summary["outputs"]["dir"] == str(out)
    assert _staging_left(tmp_path) == []


def test_interrupted_run_leaves_previous_folder_intact(landmarks, tmp_path, monkeypatch):
    out = tmp_path / "out"
    assert invoke("refine", landmarks, "-o", out, "--no-report", "-q").exit_code == 0
    before = _files(out)

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(pio, "write_trc", ctrl_c)  # after the landmark and angle tables were written
    res = invoke("refine", landmarks, "-o", out, "--no-report", "-q", "--overwrite")
    assert res.exit_code == 130
    assert _files(out) == before
    assert _staging_left(tmp_path) == []


def test_failed_first_run_leaves_nothing(landmarks, tmp_path, monkeypatch):
    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pio, "write_mot", full_disk)
    out = tmp_path / "out"
    res = invoke("refine", landmarks, "-o", out, "--no-report", "-q")
    assert res.exit_code == 1
    assert "No space left on device" in _error_line(res)
    assert not out.exists() and _staging_left(tmp_path) == []


def test_quiet_still_prints_output_folder(landmarks, tmp_path):
    out = tmp_path / "out"
    res = invoke("refine", landmarks, "-o", out, "--no-report", "-q")
    assert res.exit_code == 0
    assert res.stdout.strip().splitlines() == [
        f"outputs in {out}/: " + ", ".join(json.loads((out / "summary.json").read_text())["outputs"]["files"])
    ]


# --------------------------------------------------------------------------------------------------------------
# checked before BlazePose runs
# --------------------------------------------------------------------------------------------------------------
def test_outdir_under_a_file_is_refused_first(tmp_path, no_blazepose):
    (tmp_path / "afile").write_text("x")
    res = invoke("run", DEMO, "-o", tmp_path / "afile" / "out")
    assert res.exit_code == 1
    assert "is a file" in _error_line(res)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_outdir_is_refused_first(tmp_path, no_blazepose):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        res = invoke("run", DEMO, "-o", ro / "out")
    finally:
        ro.chmod(0o755)
    assert res.exit_code == 1
    assert "not writable" in _error_line(res)


def test_missing_intrinsics_refused_first(tmp_path, no_blazepose):
    res = invoke("run", DEMO, "-o", tmp_path / "out", "--intrinsics", tmp_path / "nothere.json")
    assert res.exit_code == 1
    assert "nothere.json" in _error_line(res)
    assert not (tmp_path / "out").exists()


def test_intrinsics_of_another_aspect_ratio_refused_first(tmp_path, no_blazepose):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"fx": 900, "fy": 900, "cx": 540, "cy": 960, "width": 1080, "height": 1920}))
    res = invoke("run", DEMO, "-o", tmp_path / "out", "--intrinsics", cal)
    assert res.exit_code == 1
    assert "different aspect ratio" in _error_line(res)


def test_intrinsics_rescaled_with_a_note(landmarks, tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"fx": 1000, "fy": 1000, "cx": 640, "cy": 360, "width": 1280, "height": 720}))
    res = invoke("refine", landmarks, "-o", tmp_path / "out", "--intrinsics", cal, "--no-report", "-q")
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: note: ")]
    assert len(notes) == 1 and "1280x720" in notes[0] and "rescaled" in notes[0]
    cam = json.loads((tmp_path / "out" / "summary.json").read_text())["camera"]
    assert cam["fx"] == pytest.approx(500.0) and cam["size_fit"] == "rescaled"


@pytest.mark.skipif(not QCA.is_file(), reason="shared Pose2Sim calibration missing")
def test_qualisys_calibration_accepted(portrait_landmarks, tmp_path):
    res = invoke(
        "refine", portrait_landmarks, "-o", tmp_path / "out", "--intrinsics", QCA, "--camera-name", "cam02",
        "--no-report", "-q",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cam = json.loads((tmp_path / "out" / "summary.json").read_text())["camera"]
    # cam02 of the file: focal length 1673.7 px (1/64-pixel units divided), 1088 px window, video 1080 px
    assert cam["fx"] == pytest.approx(1673.7, abs=0.1) and cam["width"] == 1080
    assert cam["size_fit"] == "cropped" and cam["calibrated_size"] == [1088, 1920]
    assert any("cropped" in ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: note: "))


@pytest.mark.skipif(not QCA.is_file(), reason="shared Pose2Sim calibration missing")
def test_qualisys_unknown_camera_lists_cameras(portrait_landmarks, tmp_path):
    res = invoke("refine", portrait_landmarks, "-o", tmp_path / "out", "--intrinsics", QCA, "--camera-name", "cam9")
    assert res.exit_code == 1
    assert "cam01, cam02, cam03, cam04" in _error_line(res)


def test_png_refused(tmp_path, no_blazepose):
    res = invoke("run", _still_png(tmp_path, "photo.png"), "-o", tmp_path / "out")
    assert res.exit_code == 1
    assert "still image" in _error_line(res)


def test_png_renamed_mp4_refused(tmp_path, no_blazepose):
    res = invoke("run", _still_png(tmp_path, "photo.mp4"), "-o", tmp_path / "out")
    assert res.exit_code == 1
    assert "single frame" in _error_line(res)


def test_extract_refuses_png(tmp_path, no_blazepose):
    res = invoke("extract", _still_png(tmp_path, "photo.png"), "-o", tmp_path / "lm.parquet")
    assert res.exit_code == 1
    assert "still image" in _error_line(res)


def test_unwritable_outdir_is_refused_first(tmp_path, no_blazepose, monkeypatch):
    """As root every folder is writable, so the permission check is made to fail here."""
    real_access = os.access

    def no_write(path, mode, **kwargs):
        return False if mode & os.W_OK else real_access(path, mode, **kwargs)

    monkeypatch.setattr(runner.os, "access", no_write)
    res = invoke("run", DEMO, "-o", tmp_path / "out")
    assert res.exit_code == 1
    assert "not writable" in _error_line(res)
