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


# --------------------------------------------------------------------------------------------------------------
# --rotate: a sideways recording turned upright
# --------------------------------------------------------------------------------------------------------------
N_ROT = 12


@pytest.fixture(scope="module")
def upright_and_sideways(tmp_path_factory) -> tuple[Path, Path]:
    """The bundled clip's first frames, losslessly (FFV1): as recorded, and turned a quarter counter-clockwise
    (a phone held sideways without a rotation tag: the person lies along the long side)."""
    folder = tmp_path_factory.mktemp("rot")
    cap = cv2.VideoCapture(str(DEMO))
    writers: dict[str, cv2.VideoWriter] = {}
    for _ in range(N_ROT):
        ok, frame = cap.read()
        assert ok
        for name, img in (("upright", frame), ("sideways", cv2.rotate(frame, cv2.ROTATE_90_COUNTERCLOCKWISE))):
            if name not in writers:
                h, w = img.shape[:2]
                writers[name] = cv2.VideoWriter(
                    str(folder / f"{name}.mkv"), cv2.VideoWriter_fourcc(*"FFV1"), 30.0, (w, h)
                )
                assert writers[name].isOpened(), "OpenCV cannot write FFV1 here"
            writers[name].write(img)
    cap.release()
    for vw in writers.values():
        vw.release()
    return folder / "upright.mkv", folder / "sideways.mkv"


def test_rotate_gives_the_upright_result(upright_and_sideways, tmp_path):
    """The sideways copy turned back with --rotate 90 is the upright recording pixel for pixel, so BlazePose and
    the refinement give the same person and angles (measured: identical to the last digit)."""
    pd = pytest.importorskip("pandas")
    upright, sideways = upright_and_sideways
    common = ("--no-report", "--no-people-scan", "-q")
    res = invoke("run", upright, "-o", tmp_path / "up", "--no-overlay", *common)
    assert res.exit_code == 0, res.output
    res = invoke("run", sideways, "-o", tmp_path / "turned", "--rotate", "90", *common)
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: note: ")]
    assert len(notes) == 1 and "--rotate 90° clockwise" in notes[0] and "frames turned to 640x360" in notes[0]
    a, b = pd.read_csv(tmp_path / "up" / "angles.csv"), pd.read_csv(tmp_path / "turned" / "angles.csv")
    assert a["refined_left_knee_flexion"].notna().sum() >= N_ROT // 2
    numbers = [c for c in a.columns if c not in ("person", "quality")]
    np.testing.assert_allclose(b[numbers], a[numbers], rtol=0, atol=1e-9)
    assert b["quality"].tolist() == a["quality"].tolist()
    s = json.loads((tmp_path / "turned" / "summary.json").read_text())["input"]
    assert (s["width"], s["height"], s["rotate_deg"], s["rotation_deg_applied"]) == (640, 360, 90, 0)
    ov = cv2.VideoCapture(str(tmp_path / "turned" / "overlay.mp4"))  # drawn on the turned frames
    size = (int(ov.get(cv2.CAP_PROP_FRAME_WIDTH)), int(ov.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    ov.release()
    assert size == (640, 360)


def test_extract_and_people_rotate(upright_and_sideways, tmp_path):
    """`extract --rotate` writes the turned frames' landmarks (the upright ones) and image size; `people --rotate`
    finds the person standing where the upright clip has them."""
    upright, sideways = upright_and_sideways
    for name, video, extra in (("up", upright, ()), ("turned", sideways, ("--rotate", "90"))):
        res = invoke("extract", video, "-o", tmp_path / f"{name}.parquet", *extra)
        assert res.exit_code == 0, res.output
    up, turned = pio.read_landmarks(tmp_path / "up.parquet"), pio.read_landmarks(tmp_path / "turned.parquet")
    assert (turned.width, turned.height) == (640, 360)
    np.testing.assert_array_equal(turned.normalized, up.normalized)
    res = invoke("people", sideways, "--rotate", "90", "-o", tmp_path / "people.json")
    assert res.exit_code == 0, res.output
    tracks = json.loads((tmp_path / "people.json").read_text())["tracks"]
    hip = np.nanmedian(0.5 * (up.normalized[:, 23, :2] + up.normalized[:, 24, :2]), axis=0)
    assert len(tracks) == 1
    np.testing.assert_allclose(tracks[0]["mean_hip"], hip, atol=0.05)


def test_bad_rotate_refused_first(tmp_path, no_blazepose):
    res = invoke("run", DEMO, "-o", tmp_path / "out", "--rotate", "45")
    assert res.exit_code == 1
    assert "--rotate must be 0, 90, 180 or 270" in _error_line(res)
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------------------------
# the default output folder: one per input
# --------------------------------------------------------------------------------------------------------------
def test_default_outdir_is_unique_per_input(landmarks, tmp_path, monkeypatch):
    """`refine a/demo30.parquet` then `refine b/demo30.parquet`: runs/demo30 and runs/demo30-<8 hex>, with a note;
    each input keeps its folder (a second run of the same input is refused without --overwrite)."""
    monkeypatch.chdir(tmp_path)
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "demo30.parquet").write_bytes(landmarks.read_bytes())
    res = invoke("refine", "a/demo30.parquet", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    first = json.loads((tmp_path / "runs" / "demo30" / "summary.json").read_text())["input"]
    assert first["path_resolved"] == str((tmp_path / "a" / "demo30.parquet").resolve())
    res = invoke("refine", "b/demo30.parquet", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(folders) == 2 and folders[0] == "demo30" and folders[1].startswith("demo30-")
    assert len(folders[1]) == len("demo30-") + 8
    (note,) = [ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: note: ")]
    assert "runs/demo30 holds the run of" in note and f"goes to runs/{folders[1]}" in note and "-o" in note
    second = json.loads((tmp_path / "runs" / folders[1] / "summary.json").read_text())["input"]
    assert second["path_resolved"] == str((tmp_path / "b" / "demo30.parquet").resolve())
    # the same inputs again: their own folders, refused without --overwrite, replaced with it
    res = invoke("refine", "a/demo30.parquet", "--no-report", "-q")
    assert res.exit_code == 1 and "runs/demo30 already holds files" in _error_line(res)
    res = invoke("refine", "b/demo30.parquet", "--no-report", "-q", "--overwrite")
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == folders
    again = json.loads((tmp_path / "runs" / "demo30" / "summary.json").read_text())["input"]
    assert again["path_resolved"] == first["path_resolved"]  # b --overwrite never replaced a's run


def test_default_outdir_rules(tmp_path):
    video = tmp_path / "clips" / "walk.mp4"
    root = tmp_path / "runs"
    assert runner.default_outdir(video, root=root) == (root / "walk", None)  # nothing there yet
    (root / "walk").mkdir(parents=True)
    assert runner.default_outdir(video, root=root) == (root / "walk", None)  # an empty folder
    (root / "walk" / "notes.txt").write_text("mine")
    out, note = runner.default_outdir(video, root=root)  # files of no run: never mixed in
    assert out.parent == root and out.name.startswith("walk-") and note is not None and "other files" in note
    assert runner.default_outdir(video, root=root)[0] == out  # the same name every time for this input
    assert runner.default_outdir(tmp_path / "other" / "walk.mp4", root=root)[0] != out
    assert runner.default_outdir("camera:0", "webcam", root=root) == (root / "camera0", None)


# --------------------------------------------------------------------------------------------------------------
# a calibration for a slightly larger image: codec padding (kept) or not (refused)
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("calibrated", "video", "fit"),
    [
        ((1088, 1920), (1080, 1920), "cropped"),  # Pose2Sim cam01/02: 1088-px calibration, 1080-px video
        ((1920, 1088), (1920, 1080), "cropped"),
        ((368, 640), (360, 640), "cropped"),  # the same padding on a small video (2.2 %)
        ((1280, 720), (640, 360), "rescaled"),
        ((1920, 1088), (1920, 1072), None),  # 16 px: more than a codec's padding
        ((1080, 1920), (1088, 1920), None),  # a larger video is no crop
        ((1088, 1920), (1000, 1900), None),
    ],
)
def test_calibration_size_fit(calibrated, video, fit):
    from physiopose.engine.camera import Camera

    cam = Camera(1500.0, 1500.0, calibrated[0] / 2, calibrated[1] / 2, *calibrated)
    if fit is None:
        with pytest.raises(ValueError, match=r"different aspect ratio, and not a crop of at most 15 px"):
            runner.fit_intrinsics(cam, *video, "cal.toml")
        return
    fitted, how, note = runner.fit_intrinsics(cam, *video, "cal.toml")
    assert how == fit and (fitted.width, fitted.height) == video
    if fit == "cropped":  # focal length and principal point kept, and the note says so and by how much
        assert (fitted.fx, fitted.cx, fitted.cy) == (cam.fx, cam.cx, cam.cy)
        dx, dy = calibrated[0] - video[0], calibrated[1] - video[1]
        assert f"cropped at the right/bottom edge by {dx}x{dy} px" in note and "resized" in note


# --------------------------------------------------------------------------------------------------------------
# a damaged video (issue 24): fewer frames decode than it declares
# --------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cut_video(tmp_path_factory) -> Path:
    """60 frames of the demo as MJPEG in AVI, the file cut at 40 %: the header still declares 60 frames, about 24
    decode (FFmpeg logs "overread" on the cut frame)."""
    cap = cv2.VideoCapture(str(DEMO))
    frames = [cap.read()[1] for _ in range(60)]
    cap.release()
    whole = tmp_path_factory.mktemp("cut") / "whole.avi"
    w = cv2.VideoWriter(str(whole), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (640, 360))
    for f in frames:
        w.write(f)
    w.release()
    data = whole.read_bytes()
    cut = whole.with_name("cut.avi")
    cut.write_bytes(data[: int(0.4 * len(data))])
    probe = cv2.VideoCapture(str(cut))
    assert probe.get(cv2.CAP_PROP_FRAME_COUNT) == 60
    return cut


def test_a_cut_video_is_refused(cut_video, tmp_path):
    res = invoke("run", cut_video, "-o", tmp_path / "out", "--no-overlay", "--no-people-scan")
    assert res.exit_code == 1
    line = _error_line(res)
    assert "of the 60 frames the video declares could be decoded" in line and "--allow-truncated" in line
    assert not (tmp_path / "out").exists() and _staging_left(tmp_path) == []


def test_a_cut_video_with_allow_truncated_warns_and_records_it(cut_video, tmp_path):
    out = tmp_path / "out"
    res = invoke("run", cut_video, "-o", out, "--no-overlay", "--no-people-scan", "--allow-truncated", "-q")
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.stderr.splitlines() if ln.startswith("physiopose: warning: ")]
    assert len(warnings) == 1 and "of the 60 frames the video declares could be decoded" in warnings[0]
    assert "@ 0x" not in res.stderr  # FFmpeg's own "[mjpeg @ 0x…] overread" line stays hidden
    s = json.loads((out / "summary.json").read_text())
    assert s["input"]["declared_frames"] == 60 and s["input"]["frames"] < 40
    assert s["warnings"] == [warnings[0].removeprefix("physiopose: warning: ")]
    assert "of the 60 frames the video declares" in (out / "report.html").read_text()


def test_extract_refuses_a_cut_video_too(cut_video, tmp_path):
    res = invoke("extract", cut_video, "-o", tmp_path / "lm.parquet")
    assert res.exit_code == 1 and "--allow-truncated" in _error_line(res)
    assert not (tmp_path / "lm.parquet").exists()
    res = invoke("extract", cut_video, "-o", tmp_path / "lm.parquet", "--allow-truncated")
    assert res.exit_code == 0, res.output
    assert len(pio.read_landmarks(tmp_path / "lm.parquet").time_s) < 40


def test_truncation_message_rule():
    assert runner.truncation_message("v.mp4", 100, 100) is None
    assert runner.truncation_message("v.mp4", 99, 100) is None  # one frame: a rounded count
    assert runner.truncation_message("v.mp4", 23, None) is None
    assert runner.truncation_message("v.mp4", 30, 100, max_frames=30) is None
    msg = runner.truncation_message("v.mp4", 23, 100)
    assert msg is not None and "only 23 of the 100 frames" in msg and "77 % missing" in msg


def test_refine_pdf_lists_and_writes_report_pdf(landmarks, tmp_path):
    out = tmp_path / "out"
    res = invoke("refine", landmarks, "-o", out, "--pdf", "--participant", "P-9", "-q")
    assert res.exit_code == 0, res.output
    assert (out / "report.pdf").read_bytes().startswith(b"%PDF-")
    assert "report.pdf" in json.loads((out / "summary.json").read_text())["outputs"]["files"]


def test_progress_listener_told_at_start_and_each_quarter():
    told = []
    token = runner.PROGRESS_LISTENER.set(lambda what, done, total: told.append((what, done, total)))
    try:
        with runner.progress_bar("BlazePose", 8, enabled=False) as bar:
            for _ in range(8):
                bar.advance()
    finally:
        runner.PROGRESS_LISTENER.reset(token)
    assert told == [("BlazePose", n, 8) for n in (0, 2, 4, 6, 8)]
    with runner.progress_bar("BlazePose", 8, enabled=False) as bar:  # no listener: nothing told
        bar.advance()
    assert len(told) == 5


# --------------------------------------------------------------------------------------------------------------
# the runner's entry points: one options object, checked when made; the CLI calls the same functions
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("options", "said"),
    [
        (dict(webcam=0, video="a.mp4"), "give either a VIDEO or --webcam, not both"),
        (dict(webcam=0, all_people=True), "give either --all-people or --webcam, not both"),
        (dict(webcam=-1), "--webcam must be a camera index"),
        (dict(all_people=True, person="largest"), "--person names one person"),
        (dict(all_people=True, participant="ann"), "--participant names one person"),
        (dict(all_people=True, opensim=True), "--all-people cannot be combined with --opensim"),
        (dict(all_people=True, model="lite"), "--all-people uses the multi-person landmarker"),
        (dict(model="big"), "--model must be lite, full, heavy or a MediaPipe .task file"),
        (dict(rotate=45), "--rotate must be 0, 90, 180 or 270"),
        (dict(facing="north"), "--facing must be 'median' or 'camera'"),
        (dict(mass_kg=70.0), "--mass-kg is for the OpenSim model"),
        (dict(person="tallest"), "tallest"),
        (dict(frames="9:3"), "9:3"),
        (dict(intrinsics="cam.json", hfov=60.0), "give either --intrinsics or --hfov, not both"),
    ],
)
def test_run_options_refuse_what_the_commands_refuse(options, said):
    with pytest.raises(ValueError) as err:
        runner.RunOptions(**options)
    assert said in str(err.value)


def test_run_options_are_canonical_and_frozen(tmp_path):
    opts = runner.RunOptions(video=str(tmp_path / "a.mp4"), model="LITE", prior=str(tmp_path / ".." / "p.npz"))
    assert opts.video == tmp_path / "a.mp4" and isinstance(opts.video, Path)
    assert opts.model == "lite"
    assert opts.prior == str((tmp_path.parent / "p.npz").resolve())  # a file's absolute path, as recorded
    assert runner.RunOptions(prior=" None ").prior == "none"
    with pytest.raises(AttributeError):
        opts.overwrite = True  # type: ignore[misc]


def test_refine_file_writes_what_the_cli_writes(landmarks, tmp_path):
    """The CLI only parses and prints: `physiopose refine` and runner.refine_file give the same files."""
    res = invoke("refine", landmarks, "-o", tmp_path / "cli", "--no-report", "-q", "--frames", "3:28")
    assert res.exit_code == 0, res.output
    lines: list[tuple[str, str]] = []
    outcome = runner.refine_file(
        runner.RunOptions(landmarks=landmarks, outdir=tmp_path / "py", report=False, frames="3:28"),
        runner.RunLog(lambda kind, line: lines.append((kind, line))),
    )
    assert outcome.outdir == tmp_path / "py" and outcome.run is not None and outcome.people == []
    assert outcome.summary == json.loads((tmp_path / "py" / "summary.json").read_text())
    cli_files, py_files = _files(tmp_path / "cli"), _files(tmp_path / "py")
    assert sorted(cli_files) == sorted(py_files)
    for name in ("landmarks.csv", "angles.csv", "bones.csv", "refined.trc", "angles.mot", "bone_ratios.json"):
        assert cli_files[name] == py_files[name], name
    assert all(kind in ("note", "warning") for kind, _ in lines)


def test_refine_file_refuses_a_videos_options_and_run_video_a_landmark_file(landmarks, tmp_path, no_blazepose):
    with pytest.raises(ValueError, match="rotate is for a video"):
        runner.refine_file(runner.RunOptions(landmarks=landmarks, outdir=tmp_path / "a", rotate=90))
    with pytest.raises(ValueError, match="refine a landmark file with refine_file"):
        runner.run_video(runner.RunOptions(landmarks=landmarks, outdir=tmp_path / "b"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_run_video_from_a_camera_writes_the_run_of_its_frames(landmarks, tmp_path, monkeypatch):
    """The --webcam path of run_video (no camera here: capture_webcam gives a recording's landmarks)."""
    asked: dict = {}

    def camera(index, **kwargs):
        asked.update(kwargs, index=index)
        data = runner.load_landmark_file(landmarks)
        data.kind, data.source = "webcam", f"camera:{index}"
        return data

    monkeypatch.setattr(runner, "capture_webcam", camera)
    opts = runner.RunOptions(webcam=2, outdir=tmp_path / "cam", report=False, overlay=False, hfov=70.0)
    outcome = runner.run_video(opts)
    assert asked["index"] == 2 and asked["overlay_path"] is None and asked["hfov_deg"] == 70.0
    assert outcome.summary["input"]["kind"] == "webcam" and outcome.summary["input"]["path"] == "camera:2"
    assert outcome.summary["camera"]["source"] == "hfov" and outcome.summary["camera"]["hfov_deg"] == 70.0
    assert sorted(p.name for p in outcome.outdir.iterdir()) == sorted(outcome.summary["outputs"]["files"])
    with_overlay = runner.RunOptions(webcam=2, outdir=tmp_path / "cam2", report=False)
    runner.run_video(with_overlay)
    assert asked["overlay_path"].name == "overlay.mp4"  # recorded live, into the staging folder
