"""Input hygiene (issue 9): plain landmark CSVs with a sidecar, truncated tables, rotation tags, quiet native logs."""

from __future__ import annotations

import dataclasses
import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe")
cv2 = pytest.importorskip("cv2")
pd = pytest.importorskip("pandas")
typer_testing = pytest.importorskip("typer.testing")

from physiopose import cli, runner  # noqa: E402
from physiopose import io as pio  # noqa: E402

DEMO = runner.bundled_demo()
CliRunner = typer_testing.CliRunner


def invoke(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    res = invoke("run", DEMO, "-o", out, "--max-frames", "30", "--no-overlay", "--no-report", "-q", "--no-people-scan")
    assert res.exit_code == 0, res.output
    return out


def _cut(src: Path, dst: Path, keep: float) -> Path:
    """``src`` cut at a line boundary after ``keep`` of its lines (a copy stopped mid-way)."""
    lines = src.read_text().splitlines(keepends=True)
    dst.write_text("".join(lines[: int(len(lines) * keep)]))
    return dst


def test_landmarks_csv_is_plain(run_dir):
    df = pd.read_csv(run_dir / "landmarks.csv")
    assert list(df.columns) == [*pio.LANDMARK_COLUMNS, pio.PERSON_COLUMN]
    assert df["frame"].max() == 29


def test_landmarks_csv_metadata_in_sidecar(run_dir):
    side = json.loads((run_dir / "landmarks.csv.meta.json").read_text())
    assert side["format"] == pio.CSV_META_FORMAT
    assert (side["width"], side["height"], side["frames"]) == (640, 360, 30)
    seq = pio.read_landmarks(run_dir / "landmarks.csv")
    assert (seq.width, seq.height) == (640, 360)


def test_old_csv_with_metadata_line_still_read(run_dir, tmp_path):
    old = tmp_path / "old.csv"
    old.write_text('# physiopose {"format_version": 1, "width": 640, "height": 360, "fps": 30.0}\n'
                   + (run_dir / "landmarks.csv").read_text())  # fmt: skip
    seq = pio.read_landmarks(old)
    assert seq.n_frames == 30 and (seq.width, seq.height) == (640, 360)


def test_truncated_csv_reported(run_dir, tmp_path):
    cut = _cut(run_dir / "landmarks.csv", tmp_path / "landmarks.csv", 0.5)
    (tmp_path / "landmarks.csv.meta.json").write_text((run_dir / "landmarks.csv.meta.json").read_text())
    with pytest.raises(ValueError, match="truncated: .* of the 30 frames"):
        pio.read_landmarks(cut)


def test_truncated_csv_without_sidecar_reported(run_dir, tmp_path):
    old = tmp_path / "old.csv"
    text = (run_dir / "landmarks.csv").read_text()
    old.write_text('# physiopose {"format_version": 1, "width": 640, "height": 360}\n' + text)
    cut = _cut(old, tmp_path / "cut.csv", 0.61)  # not at a frame boundary
    with pytest.raises(ValueError, match="truncated: its last frame"):
        pio.read_landmarks(cut)


def test_truncated_csv_one_line_from_refine(run_dir, tmp_path):
    cut = _cut(run_dir / "landmarks.csv", tmp_path / "landmarks.csv", 0.5)
    (tmp_path / "landmarks.csv.meta.json").write_text((run_dir / "landmarks.csv.meta.json").read_text())
    res = invoke("refine", cut, "-o", tmp_path / "out")
    assert res.exit_code == 1
    (line,) = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert line.startswith("physiopose: error: ") and "truncated" in line


def _rotated_clip(tmp_path: Path) -> Path:
    """30 frames of the demo with a 90° display matrix in the track header (as phones write)."""
    cap = cv2.VideoCapture(str(DEMO))
    plain = tmp_path / "plain.mp4"
    vw = cv2.VideoWriter(str(plain), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (640, 360))
    for _ in range(30):
        ok, frame = cap.read()
        assert ok
        vw.write(frame)
    vw.release()
    cap.release()
    data = bytearray(plain.read_bytes())
    i = data.find(b"tkhd")
    off = i + 8 + (20 if data[i + 4] == 0 else 32) + 16
    struct.pack_into(">9i", data, off, 0, 65536, 0, -65536, 0, 0, 0, 0, 1 << 30)
    rotated = tmp_path / "phone.mp4"
    rotated.write_bytes(bytes(data))
    return rotated


def test_rotation_tag_applied_and_said(tmp_path):
    res = invoke("run", _rotated_clip(tmp_path), "-o", tmp_path / "out", "--no-overlay", "--no-report", "-q",
                 "--no-people-scan")  # fmt: skip
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: note: ")]
    assert len(notes) == 1 and "rotation tag 90° applied" in notes[0] and "360x640" in notes[0]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())["input"]
    assert (s["width"], s["height"], s["rotation_deg_applied"]) == (360, 640, 90)


def test_no_native_log_lines(tmp_path):
    """MediaPipe/TFLite's start-up lines ("Created TensorFlow Lite XNNPACK delegate", absl warnings) stay off."""
    proc = subprocess.run(
        [sys.executable, "-m", "physiopose.cli", "run", str(DEMO), "-o", str(tmp_path / "out"), "--max-frames", "20",
         "--no-overlay", "--no-report", "-q"],  # the people scan loads the Tasks API too
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "XNNPACK" not in proc.stderr and "absl" not in proc.stderr and "W0000" not in proc.stderr, proc.stderr


def test_refinement_speed_excludes_compilation(run_dir, monkeypatch):
    """The first refinement of a process compiles numba's functions: that is timed apart (timings.compile_s)."""
    monkeypatch.setattr(runner, "_WARM", False)
    data = runner.load_landmark_file(run_dir / "landmarks.parquet")
    cam, _ = runner.make_camera(640, 360)
    run = runner.refine_landmarks(data, cam, progress=False)
    assert run.timings["compile_s"] > 0 and run.refine_s > 0
    summary = runner.summary_dict(run, run_dir, [])
    assert summary["timings"]["refinement_fps"] == pytest.approx(30 / run.refine_s)
    assert runner.refine_landmarks(data, cam, progress=False).timings == {}  # compiled once per process


def test_warm_up_runs_once():
    data = runner.LandmarkData(
        time_s=np.arange(3) / 30.0, normalized=np.full((3, 33, 3), np.nan), world=np.full((3, 33, 3), np.nan),
        visibility=np.full((3, 33), np.nan), width=640, height=360, fps=30.0, model="-", source="-",
        kind="landmarks",
    )  # fmt: skip
    runner._WARM = True
    assert runner.warm_up(data, None, 30.0, runner.DEFAULT_CONFIG) is None


def test_landmark_data_is_a_landmark_sequence(run_dir):
    """The runner's recording is a LandmarkSequence (the file's arrays, frame rate, size) plus how it got it."""
    path = run_dir / "landmarks.parquet"
    data = runner.load_landmark_file(path)
    seq = pio.read_landmarks(path)
    assert isinstance(data, pio.LandmarkSequence) and type(data) is runner.LandmarkData
    for name in ("time_s", "normalized", "world", "visibility", "frame"):
        np.testing.assert_array_equal(getattr(data, name), getattr(seq, name), err_msg=name)
    assert (data.fps, data.width, data.height) == (seq.fps, 640, 360)
    assert (data.kind, data.source, data.model, data.rotation_deg, data.rotate_deg) == (
        "landmarks", str(path), "(from landmark file)", 0, 0,
    )  # fmt: skip
    assert np.isnan(data.elapsed_s)
    np.testing.assert_array_equal(data.detected, seq.detected)
    cut = runner.keep_frames(dataclasses.replace(data, rotate_deg=90), 5, 10)
    assert type(cut) is runner.LandmarkData and cut.rotate_deg == 90 and cut.kind == "landmarks"
    assert cut.detected.sum() == data.detected[5:10].sum() and not cut.detected[:5].any()
