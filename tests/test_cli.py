"""The `physiopose` command end to end: a real clip through BlazePose, refinement and every output file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe")
cv2 = pytest.importorskip("cv2")
pd = pytest.importorskip("pandas")
typer_testing = pytest.importorskip("typer.testing")

from physiopose import ANGLE_NAMES, Camera, cli, refine_sequence, runner  # noqa: E402  # noqa: E402
from physiopose import io as pio  # noqa: E402
from physiopose.engine.skeleton import BONE_TYPES, LANDMARK_NAMES, bone_lengths  # noqa: E402

DEMO = runner.bundled_demo()
N_BEFORE, N_GAP, N_AFTER = 36, 12, 24
GAP = slice(N_BEFORE, N_BEFORE + N_GAP)
N_FRAMES = N_BEFORE + N_GAP + N_AFTER
CliRunner = typer_testing.CliRunner


def invoke(*args: str):
    return CliRunner().invoke(cli.app, [str(a) for a in args], catch_exceptions=False)


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(f)
    vw.release()
    return path


@pytest.fixture(scope="module")
def gap_clip(tmp_path_factory) -> Path:
    """2.4 s of the demo with 12 black frames (no person) in the middle: 36 + 12 + 24 frames at 30 frames/s."""
    cap = cv2.VideoCapture(str(DEMO))
    frames = []
    for _ in range(N_BEFORE + N_AFTER):
        ok, f = cap.read()
        assert ok
        frames.append(f)
    cap.release()
    black = [np.zeros_like(frames[0]) for _ in range(N_GAP)]
    return _write_video(tmp_path_factory.mktemp("clip") / "gap clip.mp4", frames[:N_BEFORE] + black + frames[N_BEFORE:])


@pytest.fixture(scope="module")
def run_dir(gap_clip, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    ratios = out.parent / "ratios.json"
    res = invoke("run", gap_clip, "-o", out, "--participant", "p01", "--bone-ratios", ratios)
    assert res.exit_code == 0, res.output
    assert "frames with a person" in res.stdout
    return out


def _missing(run_dir: Path) -> np.ndarray:
    """Frames without a person in the run's landmark table."""
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    return ~np.isfinite(seq.normalized[:, 0, 0])


# --------------------------------------------------------------------------------------------------------------
# files written by `physiopose run`
# --------------------------------------------------------------------------------------------------------------
def test_run_writes_every_file(run_dir):
    for name in runner.OUTPUT_FILES:
        assert (run_dir / name).is_file(), name
        assert (run_dir / name).stat().st_size > 0, name


def test_landmark_tables(run_dir):
    df, meta = pio.read_landmarks_table(run_dir / "landmarks.parquet")
    assert list(df.columns) == [*pio.LANDMARK_COLUMNS, pio.PERSON_COLUMN]
    assert set(df["source"]) == set(pio.SOURCES)
    assert len(df) == N_FRAMES * 33 * 4
    assert (meta["width"], meta["height"]) == (640, 360)
    assert meta["fps"] == pytest.approx(30.0, rel=1e-3)
    # no person in the black frames: NaN for every source; a person elsewhere
    gap_rows = df[df["frame"].between(GAP.start, GAP.stop - 1)]
    assert gap_rows[["x", "y", "z"]].isna().all().all()
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    missing = _missing(run_dir)
    assert missing[GAP].all() and not missing[: GAP.start].any()
    assert missing[GAP.stop :].mean() < 0.2  # BlazePose may need a frame or two to find the person again
    for arr in (seq.normalized, seq.world, seq.refined, seq.refined_camera):
        assert np.isnan(arr[missing]).all() and np.isfinite(arr[~missing]).all()
    assert np.isnan(seq.visibility[missing]).all()
    seq_csv = pio.read_landmarks(run_dir / "landmarks.csv")
    np.testing.assert_array_equal(seq.time_s, seq_csv.time_s)
    for name in ("normalized", "world", "refined", "refined_camera"):
        np.testing.assert_allclose(getattr(seq, name), getattr(seq_csv, name), rtol=0, atol=0, equal_nan=True)
    # container timestamps kept (i / 30 s for this constant-rate clip)
    np.testing.assert_allclose(seq.time_s, np.arange(N_FRAMES) / 30.0, atol=2e-3)
    # refined hip-centred, camera frame in front of the camera
    ok = np.isfinite(seq.refined[:, 0, 0])
    hip_mid = 0.5 * (seq.refined[ok, 23] + seq.refined[ok, 24])
    np.testing.assert_allclose(hip_mid, 0.0, atol=1e-9)
    assert (seq.refined_camera[ok][..., 2] > 0).all()


def test_landmark_tables_name_the_person_of_each_frame_as_angles_csv_does(run_dir):
    angles = pd.read_csv(run_dir / "angles.csv")
    for name in ("landmarks.csv", "landmarks.parquet"):
        df = pd.read_csv(run_dir / name) if name.endswith(".csv") else pd.read_parquet(run_dir / name)
        per_frame = df.groupby("frame")[pio.PERSON_COLUMN].agg(["first", "nunique"])
        assert (per_frame["nunique"] <= 1).all(), name  # one id for all of a frame's rows
        np.testing.assert_array_equal(per_frame["first"].to_numpy(dtype=float), angles["person"].to_numpy(dtype=float))


def test_angles_csv(run_dir):
    df = pd.read_csv(run_dir / "angles.csv")
    expected = (
        ["frame", "time_s", "person"]
        + [f"blazepose_{a}" for a in ANGLE_NAMES]
        + [f"refined_{a}" for a in ANGLE_NAMES]
        + list(runner.QUALITY_COLUMNS)
    )
    assert list(df.columns) == expected
    assert len(df) == N_FRAMES
    assert df["frame"].tolist() == list(range(N_FRAMES))
    angle_cols = expected[3 : 3 + 2 * len(ANGLE_NAMES)]
    missing = _missing(run_dir)
    assert missing[GAP].all()
    assert df.loc[missing, angle_cols].isna().all().all()
    # one person in the clip: person 0 wherever someone is seen, empty where nobody is
    assert df.loc[missing, "person"].isna().all() and (df.loc[~missing, "person"] == 0).all()
    rest = df.loc[~missing]
    assert rest[angle_cols].notna().all().all()
    assert ((rest[angle_cols] >= 0) & (rest[angle_cols] <= 180)).all().all()
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    from physiopose.engine.angles import body_angles

    np.testing.assert_allclose(
        df["refined_left_knee_flexion"], body_angles(seq.refined)["left_knee_flexion"], rtol=1e-9, equal_nan=True
    )


def test_bones_csv(run_dir):
    df = pd.read_csv(run_dir / "bones.csv")
    bones = list(bone_lengths(np.zeros((33, 3))))
    expected = (
        ["frame", "time_s", "person"]
        + [f"blazepose_{b}" for b in bones]
        + [f"refined_{b}" for b in bones]
        + [f"ratio_{t}" for t in BONE_TYPES]
    )
    assert list(df.columns) == expected
    assert len(df) == N_FRAMES
    length_cols = [c for c in expected if c.startswith(("blazepose_", "refined_"))]
    missing = _missing(run_dir)
    assert df.loc[missing, length_cols].isna().all().all()
    ratio_cols = [f"ratio_{t}" for t in BONE_TYPES]
    assert df[ratio_cols].notna().all().all()  # the Kalman state exists in every frame
    rest = df.loc[~missing]
    assert (rest[length_cols] > 0).all().all()
    # the refined skeleton holds its proportions: refined femur / tibia follows the Kalman ratios
    np.testing.assert_allclose(
        rest["refined_left_femur"] / rest["refined_left_tibia"], rest["ratio_femur"] / rest["ratio_tibia"], rtol=0.05
    )


def test_trc_header_and_content(run_dir):
    lines = (run_dir / "refined.trc").read_text().split("\n")
    assert lines[0] == "PathFileType\t4\t(X/Y/Z)\trefined.trc"
    assert (
        lines[1]
        == "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames"
    )
    rate, cam_rate, n_frames, n_markers, units, orig_rate, start, orig_n = lines[2].split("\t")
    assert float(rate) == pytest.approx(30.0, rel=1e-3) and rate == cam_rate == orig_rate
    assert (int(n_frames), int(n_markers), units, start, int(orig_n)) == (N_FRAMES, 33, "m", "1", N_FRAMES)
    names = lines[3].split("\t")
    assert names[:2] == ["Frame#", "Time"] and names[2 : 2 + 3 * 33 : 3] == list(LANDMARK_NAMES)
    assert not any(n for k, n in enumerate(names[2:]) if k % 3)
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"]
    assert lines[5] == ""
    assert lines[6].startswith("1\t0")
    trc = pio.read_trc(run_dir / "refined.trc")
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    np.testing.assert_allclose(trc.markers, seq.refined, atol=1e-12, equal_nan=True)
    assert np.isnan(trc.markers[GAP]).all()
    raw = pio.read_trc(run_dir / "refined.trc", convert_axes=False)  # OpenSim's Y up: the head above the hips
    ok = np.isfinite(raw.markers[:, 0, 1])
    assert (raw.markers[ok, 0, 1] > 0).mean() > 0.9


def test_mot_header_and_content(run_dir):
    lines = (run_dir / "angles.mot").read_text().split("\n")
    assert lines[:6] == [
        "angles",
        "version=1",
        f"nRows={N_FRAMES}",
        f"nColumns={1 + len(ANGLE_NAMES)}",
        "inDegrees=yes",
        "endheader",
    ]
    assert lines[6].split("\t") == ["time", *ANGLE_NAMES]
    mot = pio.read_mot(run_dir / "angles.mot")
    df = pd.read_csv(run_dir / "angles.csv")
    assert list(mot.columns) == list(ANGLE_NAMES)
    for name in ANGLE_NAMES:
        np.testing.assert_allclose(mot.columns[name], df[f"refined_{name}"], equal_nan=True)
    assert np.isnan(mot.columns["left_knee_flexion"][GAP]).all()


def test_summary_json(run_dir, gap_clip):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["physiopose_version"] == __import__("physiopose").__version__
    assert s["input"]["path"] == str(gap_clip) and s["input"]["kind"] == "video"
    assert (s["input"]["width"], s["input"]["height"], s["input"]["frames"]) == (640, 360, N_FRAMES)
    assert s["model"].startswith("mediapipe-") and "pose" in s["model"]
    assert s["camera"]["source"] == "default" and s["camera"]["hfov_deg"] == pytest.approx(65.0)
    assert s["parameters"]["cutoff_hz"] == 10.0 and "w_sight" in s["parameters"]
    assert s["participant"] == "p01"
    summ = s["summary"]
    n_person = int((~_missing(run_dir)).sum())
    assert summ["frames"] == N_FRAMES and summ["frames_with_person"] == n_person <= N_FRAMES - N_GAP
    assert summ["detection_rate"] == pytest.approx(n_person / N_FRAMES)
    for side in ("blazepose", "refined"):
        assert set(summ["mean_angles_deg"][side]) == set(ANGLE_NAMES)
        assert summ["bone_length_variance_mm2"][side]["mean"] > 0
    assert s["timings"]["blazepose_fps"] > 0 and s["timings"]["refinement_fps"] > 0
    assert set(s["outputs"]["files"]) == set(runner.OUTPUT_FILES)


def test_overlay_frame_count(run_dir):
    cap = cv2.VideoCapture(str(run_dir / "overlay.mp4"))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        assert frame.shape == (360, 640, 3)
        n += 1
    cap.release()
    assert n == N_FRAMES


def test_report_html(run_dir):
    text = (run_dir / "report.html").read_text()
    assert text.startswith("<!DOCTYPE html>")
    assert text.count("data:image/png;base64,") == 5  # angles, angle definitions, bones, ratios, 3D view
    assert "Body angles over time" in text and "Bone lengths over time" in text and "3D view" in text


def test_bone_ratios_stored_for_participant(run_dir):
    ratios = run_dir.parent / "ratios.json"
    assert pio.list_participants(ratios) == ["p01"]
    state = pio.read_bone_ratios(ratios, "p01")
    assert set(state["ratios"]) == set(BONE_TYPES)
    assert pio.read_bone_ratios(run_dir / "bone_ratios.json", "p01") == state


# --------------------------------------------------------------------------------------------------------------
# refine / extract / the bundled demo
# --------------------------------------------------------------------------------------------------------------
def test_refine_from_landmark_file_reuses_bone_ratios(run_dir, tmp_path):
    # a copy: the shared run's ratios file must stay as the run wrote it (other tests read it, in any order)
    ratios = tmp_path / "ratios.json"
    shutil.copyfile(run_dir.parent / "ratios.json", ratios)
    res = invoke(
        "refine",
        run_dir / "landmarks.csv",
        "-o",
        tmp_path / "r",
        "--participant",
        "p01",
        "--bone-ratios",
        ratios,
        "--height-m",
        "1.75",
        "--no-report",
        "-q",
    )
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["bone_ratios_source"].startswith("loaded from") and s["height_m"] == 1.75
    assert s["input"]["kind"] == "landmarks" and s["input"]["frames"] == N_FRAMES
    assert not (tmp_path / "r" / "overlay.mp4").exists() and not (tmp_path / "r" / "report.html").exists()
    state = pio.read_bone_ratios(ratios, "p01")
    n_before = json.loads((run_dir / "bone_ratios.json").read_text())["participants"]["p01"]["n_updates"]
    assert sum(state["n_updates"].values()) > sum(n_before.values())  # the second video added measurements
    seq = pio.read_landmarks(tmp_path / "r" / "landmarks.parquet")
    assert np.isnan(seq.refined[GAP]).all()


def test_refine_json_with_intrinsics_and_video(run_dir, tmp_path):
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    pio.write_landmarks_json(tmp_path / "lm.json", seq)
    toml = tmp_path / "calib.toml"  # a 1280x720 calibration: rescaled to the 640x360 video
    toml.write_text(
        '[cam_01]\nname = "front"\nsize = [1280.0, 720.0]\n'
        "matrix = [[1000.0, 0.0, 640.0], [0.0, 1000.0, 360.0], [0.0, 0.0, 1.0]]\n"
    )
    res = invoke(
        "refine",
        tmp_path / "lm.json",
        "-o",
        tmp_path / "j",
        "--intrinsics",
        toml,
        "--video",
        run_dir / "overlay.mp4",
        "--no-report",
        "-q",
    )
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "j" / "summary.json").read_text())
    assert s["camera"]["source"] == "intrinsics" and s["camera"]["fx"] == pytest.approx(500.0)
    assert s["camera"]["rescaled_from"] == [1280, 720]
    assert (tmp_path / "j" / "overlay.mp4").is_file()


def test_extract_then_refine_with_hfov(tmp_path):
    lm = tmp_path / "demo_landmarks.parquet"
    res = invoke("extract", DEMO, "-o", lm, "--max-frames", "30")
    assert res.exit_code == 0, res.output
    seq = pio.read_landmarks(lm)
    assert seq.n_frames == 30 and seq.refined is None and (seq.width, seq.height) == (640, 360)
    res = invoke("refine", lm, "-o", tmp_path / "out", "--hfov", "50", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["camera"]["source"] == "hfov" and s["camera"]["hfov_deg"] == pytest.approx(50.0)


def test_run_without_arguments_uses_bundled_demo(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = invoke("run", "--no-overlay", "--no-report")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "runs" / "demo" / "summary.json").read_text())
    assert s["input"]["path"] == str(DEMO) and s["input"]["frames"] == 120
    assert s["summary"]["detection_rate"] > 0.9
    assert "mean body angles" in res.stdout


def test_demo_clip_is_small():
    assert DEMO.stat().st_size < 2_000_000
    assert (DEMO.parent / "README.md").read_text().count("BSD-3-Clause") >= 1


def test_help_lists_commands():
    res = invoke("--help")
    assert res.exit_code == 0
    for name in ("run", "refine", "extract"):
        assert name in res.stdout


# --------------------------------------------------------------------------------------------------------------
# bad input: one line on stderr, non-zero exit, no traceback (real console script, as a user runs it)
# --------------------------------------------------------------------------------------------------------------
def _cli_subprocess(*args, cwd: Path) -> subprocess.CompletedProcess:
    code = "from physiopose.cli import main; main()"
    return subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        env={**__import__("os").environ, "PHYSIOPOSE_DEBUG": ""},
    )


def _bad_inputs(tmp: Path) -> dict[str, list]:
    (tmp / "not_a_video.mp4").write_bytes(b"this is not a video\n" * 50)
    _write_video(tmp / "nobody.mp4", [np.zeros((120, 160, 3), np.uint8)] * 10)
    (tmp / "wrong_columns.csv").write_text("frame,time_s,landmark,x,y\n0,0.0,0,0.5,0.5\n")
    from physiopose.synthetic import synthetic_recording

    rec = synthetic_recording(n_frames=5, fps=30.0, seed=1)
    df = pio.landmarks_to_frame(
        np.arange(5) / 30, {"blazepose_normalized": rec.normalized, "blazepose_world": rec.world}, rec.visibility
    )
    df.drop(columns="visibility").to_csv(tmp / "missing_column.csv", index=False)
    df.to_csv(tmp / "valid.csv", index=False)
    (tmp / "bad_ratios.json").write_text('{"hello": 1}')
    return {
        "missing file": ["run", tmp / "missing.mp4", "-o", tmp / "o1"],
        "not a video": ["run", tmp / "not_a_video.mp4", "-o", tmp / "o2"],
        "no person": ["run", tmp / "nobody.mp4", "-o", tmp / "o3"],
        "wrong columns": ["refine", tmp / "wrong_columns.csv", "-o", tmp / "o4"],
        "missing column": ["refine", tmp / "missing_column.csv", "-o", tmp / "o5"],
        "missing landmarks": ["refine", tmp / "missing.parquet"],
        "bad bone-ratio file": ["refine", tmp / "valid.csv", "--bone-ratios", tmp / "bad_ratios.json"],
        "no webcam": ["run", "--webcam", "57", "-o", tmp / "o6"],
        "bad model": ["extract", DEMO, "-o", tmp / "x.parquet", "--model", tmp / "nothere.task"],
        "bad output suffix": ["extract", DEMO, "-o", tmp / "x.txt"],
    }


@pytest.mark.parametrize(
    "case",
    [
        "missing file",
        "not a video",
        "no person",
        "wrong columns",
        "missing column",
        "missing landmarks",
        "bad bone-ratio file",
        "no webcam",
        "bad model",
        "bad output suffix",
    ],
)
def test_bad_input_one_line_error(case, tmp_path):
    args = _bad_inputs(tmp_path)[case]
    proc = _cli_subprocess(*args, cwd=tmp_path)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("physiopose: error: ")
    if case == "no person":
        assert "no person" in lines[0]
    if case in ("wrong columns", "missing column"):
        assert "column" in lines[0]


# --------------------------------------------------------------------------------------------------------------
# pieces
# --------------------------------------------------------------------------------------------------------------
def test_refine_landmarks_matches_refine_sequence(short_recording):
    rec = short_recording
    n = rec.normalized.copy()
    w = rec.world.copy()
    v = rec.visibility.copy()
    n[20:25] = np.nan
    w[20:25] = np.nan
    t = np.arange(len(v)) / rec.fps
    data = runner.LandmarkData(
        t, n, w, v, fps=rec.fps, width=rec.camera.width, height=rec.camera.height, model="synthetic",
        source="synthetic", kind="landmarks",
    )  # fmt: skip
    run = runner.refine_landmarks(data, rec.camera, progress=False)
    ref = refine_sequence(n, w, v, fps=run.fps, camera=rec.camera)  # the rate estimated from the time stamps
    np.testing.assert_array_equal(run.result.world, ref.world)
    np.testing.assert_array_equal(run.result.ratio_history, ref.ratio_history)
    for k in ANGLE_NAMES:
        np.testing.assert_array_equal(run.result.angles[k], ref.angles[k])


def test_frame_rate_from_timestamps():
    t = np.cumsum(np.r_[0.0, np.full(50, 1 / 30), np.full(5, 1 / 15)])  # a variable-frame-rate stretch
    fps, source = runner.choose_fps(t, 29.0)
    assert fps == pytest.approx(30.0) and source == "median time step"
    assert runner.choose_fps(np.array([0.0]), 25.0) == (25.0, "container nominal rate")
    assert runner.config_for_fps(15.0).cutoff_hz == pytest.approx(6.0)
    assert runner.config_for_fps(30.0).cutoff_hz == 10.0
    s = runner.strictly_increasing(np.array([0.0, 0.033, 0.033, 0.1]), 30.0)
    assert np.all(np.diff(s) > 0) and s[0] == 0.0 and s[-1] == 0.1


def test_make_camera_options(tmp_path):
    cam, info = runner.make_camera(1920, 1080)
    assert cam == Camera.from_fov(1920, 1080) and info["source"] == "default"
    cam, info = runner.make_camera(1920, 1080, hfov_deg=70.0)
    assert cam.hfov_deg == pytest.approx(70.0)
    p = tmp_path / "k.json"
    p.write_text(json.dumps({"fx": 1400, "fy": 1400, "cx": 960, "cy": 540, "width": 1920, "height": 1080}))
    cam, info = runner.make_camera(1920, 1080, intrinsics=p)
    assert cam.fx == 1400 and info["source"] == "intrinsics"
    with pytest.raises(ValueError, match="aspect ratio"):
        runner.make_camera(1080, 1920, intrinsics=p)
    with pytest.raises(ValueError, match="not both"):
        runner.make_camera(1920, 1080, intrinsics=p, hfov_deg=60.0)


def test_optional_commands_register(monkeypatch):
    import typer

    fake = types.ModuleType("physiopose.evaluation.cli")

    def register(app):
        @app.command("evaluate")
        def evaluate() -> None:
            """fake"""
            typer.echo("evaluated")

    fake.register = register
    monkeypatch.setitem(sys.modules, "physiopose.evaluation.cli", fake)
    app = typer.Typer()

    @app.command()
    def other() -> None:
        pass

    cli._register_optional_commands(app)  # physiopose.service.cli may be absent: skipped
    assert CliRunner().invoke(app, ["evaluate"]).stdout.strip() == "evaluated"


def test_optional_command_with_broken_dependency_is_not_hidden(monkeypatch):
    import importlib

    real = importlib.import_module

    def fake_import(name, *a, **k):
        if name == "physiopose.evaluation.cli":
            raise ModuleNotFoundError("No module named 'scipy_x'", name="scipy_x")
        return real(name, *a, **k)

    monkeypatch.setattr(importlib, "import_module", fake_import)
    import typer

    with pytest.raises(ModuleNotFoundError, match="scipy_x"):
        cli._register_optional_commands(typer.Typer())


def test_angles_csv_quality_column_flags_the_black_frames(run_dir):
    df = pd.read_csv(run_dir / "angles.csv")
    missing = _missing(run_dir)
    assert (df.loc[missing, "quality"] == "no_person").all()
    assert df.loc[~missing, "quality"].map(lambda q: "no_person" not in q).all()
    assert df.loc[~missing, ["visibility", "ray_residual_mm", "blazepose_disagreement_deg"]].notna().all().all()


def test_summary_json_quality_motion_and_warnings(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    q = s["quality"]
    assert q["frames"] == N_FRAMES and q["flags"]["no_person"]["frames"] == int(_missing(run_dir).sum())
    assert isinstance(s["warnings"], list)
    df = pd.read_csv(run_dir / "angles.csv")
    for name in ANGLE_NAMES:  # the range of motion of angles.csv's refined columns
        rom = s["summary"]["range_of_motion"][name]
        col = df[f"refined_{name}"]
        assert rom["min_deg"] == pytest.approx(col.min()) and rom["max_deg"] == pytest.approx(col.max())
        assert rom["min_frame"] == int(col.idxmin()) and rom["max_frame"] == int(col.idxmax())
        assert s["summary"]["repetitions"][name]["count"] == len(s["summary"]["repetitions"][name]["peak_frames"])


def test_report_command_writes_the_pdf_of_a_run(run_dir, tmp_path):
    if not shutil.which("pdftotext"):
        pytest.skip("pdftotext (poppler-utils) not installed")
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    res = invoke("report", copy, "--pdf")
    assert res.exit_code == 0, res.output
    text = subprocess.run(["pdftotext", str(copy / "report.pdf"), "-"], capture_output=True, text=True).stdout
    assert "Participant: p01" in text and "Range of motion and repetitions" in text
    assert "report.pdf" in json.loads((copy / "summary.json").read_text())["outputs"]["files"]
    again = invoke("report", copy, "--pdf")
    assert again.exit_code == 1 and "give --overwrite" in again.stderr


def test_report_command_needs_pdf(run_dir):
    res = invoke("report", run_dir)
    assert res.exit_code == 1 and res.stderr.strip() == (
        "physiopose: error: give --pdf (report.html is written by `run` and `refine` themselves)"
    )


def test_help_is_120_columns_off_a_terminal_and_cuts_no_default():
    res = invoke("serve", "--help")
    assert res.exit_code == 0, res.output
    widths = {len(line) for line in res.stdout.splitlines() if line.startswith("╭")}
    assert widths == {cli.HELP_WIDTH}
    assert "…" not in res.stdout  # the defaults (a SQLite URL, a folder under ~/.local/share) in full
