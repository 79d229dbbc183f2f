"""Tests of the BlazePose front end (physiopose.capture) on short clips written at test time."""

from __future__ import annotations

import dataclasses
import os
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from physiopose import capture
from physiopose.capture import CaptureResult, FrameLandmarks, LandmarkStream, extract_landmarks, iter_landmarks
from physiopose.io import LandmarkSequence, read_landmarks, write_landmarks

DATA = Path("/work/shared/data")
DEMO = DATA / "sports2d-demo" / "demo.mp4"
N_PERSON = 24
N_BLACK = 4
SIZE = (884, 496)  # demo.mp4 (1768x994) halved, even height for the mp4v encoder


def _writer(path: Path, fps: float, size: tuple[int, int]):
    cv2 = pytest.importorskip("cv2")
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    assert vw.isOpened(), "OpenCV cannot write mp4v here"
    return vw


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """N_BLACK black frames then N_PERSON frames of the Sports2D demo (30 fps)."""
    cv2 = pytest.importorskip("cv2")
    if not DEMO.is_file():
        pytest.skip(f"development video missing: {DEMO}")
    path = tmp_path_factory.mktemp("clip") / "clip.mp4"
    vw = _writer(path, 30.0, SIZE)
    for _ in range(N_BLACK):
        vw.write(np.zeros((SIZE[1], SIZE[0], 3), np.uint8))
    cap = cv2.VideoCapture(str(DEMO))
    for i in range(10 + N_PERSON):  # skip the demo's first frames (people still entering)
        ok, frame = cap.read()
        assert ok
        if i >= 10:
            vw.write(cv2.resize(frame, SIZE, interpolation=cv2.INTER_AREA))
    cap.release()
    vw.release()
    return path


@pytest.fixture(scope="module")
def result(clip: Path) -> LandmarkSequence:
    pytest.importorskip("mediapipe")
    return extract_landmarks(clip)


def test_import_is_lazy() -> None:
    code = "import sys, physiopose.capture; print('mediapipe' in sys.modules, 'cv2' in sys.modules)"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_shapes_and_ranges(result: LandmarkSequence) -> None:
    T = N_BLACK + N_PERSON
    assert result.normalized.shape == (T, 33, 3)
    assert result.world.shape == (T, 33, 3)
    assert result.visibility.shape == (T, 33)
    assert result.presence.shape == (T, 33)
    assert result.time_s.shape == (T,)
    assert (result.width, result.height) == SIZE
    assert result.fps == pytest.approx(30.0)
    assert "tasks.PoseLandmarker" in result.model and result.model.endswith(":pose_landmarker_full.task")
    det = result.detected
    assert det[N_BLACK:].mean() > 0.8, "the person should be found in most demo frames"
    xy = result.normalized[det, :, :2]
    assert np.all(np.isfinite(xy))
    assert -0.5 < xy.min() and xy.max() < 1.5  # BlazePose may extrapolate slightly outside the image
    body = result.normalized[det][:, [11, 12, 23, 24], :2]
    assert 0.0 < body.min() and body.max() < 1.0
    vis = result.visibility[det]
    assert np.all((vis >= 0) & (vis <= 1))
    w = result.world[det]
    assert np.abs(w).max() < 2.0  # metres, hip-centred
    hip_mid = 0.5 * (w[:, 23] + w[:, 24])
    assert np.abs(hip_mid).max() < 0.05
    pres = result.presence[det]
    assert np.all((pres >= 0) & (pres <= 1))  # the Tasks API reports presence
    assert np.all(np.isnan(result.presence[~det]))


def test_time_monotone(result: LandmarkSequence) -> None:
    t = result.time_s
    assert t[0] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t, np.arange(len(t)) / 30.0, atol=2e-3)


def test_no_person_rows_are_nan_and_kept(result: LandmarkSequence) -> None:
    assert not result.detected[:N_BLACK].any()
    for arr in (result.normalized[:N_BLACK], result.world[:N_BLACK], result.visibility[:N_BLACK]):
        assert np.all(np.isnan(arr))


def test_all_black_video(tmp_path: Path) -> None:
    pytest.importorskip("mediapipe")
    path = tmp_path / "black.mp4"
    vw = _writer(path, 25.0, (320, 240))
    for _ in range(8):
        vw.write(np.zeros((240, 320, 3), np.uint8))
    vw.release()
    res = extract_landmarks(path)
    assert res.n_frames == 8 and not res.detected.any()
    assert np.all(np.isnan(res.normalized)) and np.all(np.isnan(res.world)) and np.all(np.isnan(res.visibility))
    assert np.all(np.diff(res.time_s) > 0) and res.fps == pytest.approx(25.0)


def test_rotation_metadata_is_applied(tmp_path: Path) -> None:
    """A 90° display matrix in the track header must give portrait frames (width and height swapped)."""
    pytest.importorskip("mediapipe")
    plain = tmp_path / "plain.mp4"
    vw = _writer(plain, 30.0, (160, 96))
    for _ in range(3):
        vw.write(np.zeros((96, 160, 3), np.uint8))
    vw.release()
    data = bytearray(plain.read_bytes())
    i = data.find(b"tkhd")
    assert i > 0
    version = data[i + 4]
    off = i + 8 + (20 if version == 0 else 32) + 16  # fields before the matrix, then reserved/layer/volume
    assert struct.unpack(">9i", data[off : off + 36]) == (65536, 0, 0, 0, 65536, 0, 0, 0, 1 << 30)
    struct.pack_into(">9i", data, off, 0, 65536, 0, -65536, 0, 0, 0, 0, 1 << 30)
    rotated = tmp_path / "rotated.mp4"
    rotated.write_bytes(bytes(data))
    assert (extract_landmarks(plain).width, extract_landmarks(plain).height) == (160, 96)
    res = extract_landmarks(rotated)
    assert (res.width, res.height) == (96, 160)
    assert res.n_frames == 3


def test_iter_landmarks_and_stream(clip: Path) -> None:
    pytest.importorskip("mediapipe")
    frames = list(iter_landmarks(clip, max_frames=N_BLACK + 3))
    assert len(frames) == N_BLACK + 3
    assert all(isinstance(f, FrameLandmarks) for f in frames)
    assert [f.index for f in frames] == list(range(N_BLACK + 3))
    assert not frames[0].detected and frames[0].normalized.shape == (33, 3)
    with LandmarkStream(clip, max_frames=2, return_images=True) as stream:
        got = list(stream)
        assert (stream.width, stream.height) == SIZE and stream.fps == pytest.approx(30.0)
    assert got[0].image is not None and got[0].image.shape == (SIZE[1], SIZE[0], 3)


def test_npz_round_trip(result: LandmarkSequence, tmp_path: Path) -> None:
    path = tmp_path / "lm" / "clip.npz"
    result.save_npz(path)
    back = LandmarkSequence.load_npz(path)
    assert back.n_frames == result.n_frames and back.model == result.model
    assert (back.width, back.height, back.fps) == (result.width, result.height, result.fps)
    np.testing.assert_allclose(back.normalized, result.normalized, atol=1e-6, equal_nan=True)
    np.testing.assert_array_equal(back.detected, result.detected)


def _assert_same_sequence(a: LandmarkSequence, b: LandmarkSequence) -> None:
    """Every compared field of the two sequences equal (arrays bit for bit, NaN where NaN)."""
    for f in dataclasses.fields(LandmarkSequence):
        if not f.compare:
            continue
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


def test_capture_is_a_landmark_sequence(clip: Path, result: LandmarkSequence) -> None:
    assert CaptureResult is LandmarkSequence  # the old name, kept for users
    assert type(result) is LandmarkSequence
    assert result.presence is not None and np.isfinite(result.presence[result.detected]).all()
    assert result.fps == pytest.approx(30.0) and result.source == str(clip)
    assert result.model.endswith("tasks.PoseLandmarker:pose_landmarker_full.task")
    assert np.isfinite(result.elapsed_s) and result.elapsed_s > 0
    np.testing.assert_array_equal(result.frame, np.arange(N_BLACK + N_PERSON))


@pytest.mark.parametrize("suffix", [".parquet", ".csv", ".json"])
def test_capture_round_trips_through_landmark_files(result: LandmarkSequence, tmp_path: Path, suffix: str) -> None:
    """A capture written by io's writer reads back as the same LandmarkSequence: everything a landmark file
    stores (times, frames, the three arrays, frame rate, image size) bit for bit; presence, model and source are
    not stored in a landmark file (docs/FILES.md), so they come back as None and empty."""
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    path = write_landmarks(tmp_path / f"lm{suffix}", result)
    back = read_landmarks(path)
    assert type(back) is LandmarkSequence
    expected = dataclasses.replace(result, presence=None, model="", source="")
    _assert_same_sequence(back, expected)
    np.testing.assert_array_equal(back.detected, result.detected)
    assert back.n_frames == N_BLACK + N_PERSON and not back.detected[:N_BLACK].any()


def test_task_path_is_the_same_model_as_its_name(clip: Path, tmp_path: Path) -> None:
    """A .task given by path runs the same network as the shipped bundle of that name: same landmarks."""
    pytest.importorskip("mediapipe")
    import shutil

    task = shutil.copyfile(capture.bundled_model("lite"), tmp_path / "my_model.task")
    by_path = extract_landmarks(clip, model=task, max_frames=N_BLACK + 6)
    by_name = extract_landmarks(clip, model="lite", max_frames=N_BLACK + 6)
    assert by_path.model.endswith(":my_model.task") and by_name.model.endswith(":pose_landmarker_lite.task")
    np.testing.assert_array_equal(by_path.normalized, by_name.normalized)


def test_lite_and_full_are_different_networks_on_the_same_person(clip: Path, result: LandmarkSequence) -> None:
    pytest.importorskip("mediapipe")
    lite = extract_landmarks(clip, model="lite")
    both = lite.detected & result.detected
    assert both.sum() > 10
    diff = np.abs(lite.normalized[both, :, :2] - result.normalized[both, :, :2])
    assert 0 < np.median(diff) < 0.02  # another network (not the same bytes), but the same person


def test_missing_file() -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        extract_landmarks("/nonexistent/video.mp4")


def test_not_a_video(tmp_path: Path) -> None:
    pytest.importorskip("cv2")
    bad = tmp_path / "notes.mp4"
    bad.write_text("this is not a video\n" * 50)
    with pytest.raises(ValueError, match="video"):
        extract_landmarks(bad)
    with pytest.raises(ValueError, match="not a file"):
        extract_landmarks(tmp_path)


def test_bad_model_argument(clip: Path, tmp_path: Path) -> None:
    pytest.importorskip("mediapipe")
    with pytest.raises(ValueError, match="model"):
        extract_landmarks(clip, model="enormous")
    with pytest.raises(FileNotFoundError):
        extract_landmarks(clip, model=tmp_path / "absent.task")


def test_mediapipe_missing_message(clip: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # makes `import mediapipe` raise ImportError
    with pytest.raises(ImportError, match=r"pip install physiopose\[video\]"):
        extract_landmarks(clip)


# --------------------------------------------------------------------------------------------------------------
# --rotate: a further clockwise turn after the rotation tag
# --------------------------------------------------------------------------------------------------------------
def test_rotate_frame_turns_clockwise() -> None:
    pytest.importorskip("cv2")
    from physiopose.capture import rotate_frame

    img = np.array([[1, 2, 3], [4, 5, 6]])  # 2 rows, 3 columns
    # clockwise by a quarter: the left column (1, 4) becomes the top row, read from the bottom up
    np.testing.assert_array_equal(rotate_frame(img, 90), [[4, 1], [5, 2], [6, 3]])
    np.testing.assert_array_equal(rotate_frame(img, 180), [[6, 5, 4], [3, 2, 1]])
    np.testing.assert_array_equal(rotate_frame(img, 270), [[3, 6], [2, 5], [1, 4]])
    assert rotate_frame(img, 0) is img


@pytest.mark.parametrize("bad", [45, -90, 360, True])
def test_rotate_other_angles_refused(bad) -> None:
    from physiopose.capture import check_rotation

    with pytest.raises(ValueError, match="--rotate must be 0, 90, 180 or 270"):
        check_rotation(bad)


def _tagged_clip(tmp_path: Path) -> tuple[Path, Path]:
    """A 160x96 clip with a white block in its top-left corner, plain and with a 90° rotation tag."""
    plain = tmp_path / "plain.mp4"
    vw = _writer(plain, 30.0, (160, 96))
    for _ in range(3):
        f = np.zeros((96, 160, 3), np.uint8)
        f[:32, :32] = 255
        vw.write(f)
    vw.release()
    data = bytearray(plain.read_bytes())
    i = data.find(b"tkhd")
    off = i + 8 + (20 if data[i + 4] == 0 else 32) + 16
    struct.pack_into(">9i", data, off, 0, 65536, 0, -65536, 0, 0, 0, 0, 1 << 30)
    tagged = tmp_path / "tagged.mp4"
    tagged.write_bytes(bytes(data))
    return plain, tagged


def _bright_corner(img: np.ndarray) -> str:
    h, w = img.shape[:2]
    q = {
        "top-left": img[: h // 2, : w // 2],
        "top-right": img[: h // 2, w // 2 :],
        "bottom-left": img[h // 2 :, : w // 2],
        "bottom-right": img[h // 2 :, w // 2 :],
    }
    return max(q, key=lambda k: float(q[k].mean()))


def test_rotate_is_applied_after_the_tag(tmp_path: Path) -> None:
    """The tag turns the stored frame a quarter clockwise (top-left → top-right); --rotate 90 turns that picture
    a further quarter (→ bottom-right, 180° from the stored frame); probe_video and read_frames agree."""
    pytest.importorskip("cv2")
    from physiopose.capture import probe_video, read_frames

    plain, tagged = _tagged_clip(tmp_path)
    assert _bright_corner(read_frames(plain, {0})[0]) == "top-left"
    assert _bright_corner(read_frames(plain, {0}, rotate=90)[0]) == "top-right"
    shown = read_frames(tagged, {0, 2})
    assert sorted(shown) == [0, 2] and shown[0].shape[:2] == (160, 96)
    assert _bright_corner(shown[0]) == "top-right"
    both = read_frames(tagged, {1}, rotate=90)[1]
    assert both.shape[:2] == (96, 160) and _bright_corner(both) == "bottom-right"
    info = probe_video(tagged, rotate=90)
    assert (info.width, info.height, info.rotation_deg, info.rotate_deg) == (160, 96, 90, 90)
    assert info.rotation_note is not None
    assert "rotation tag 90° applied, --rotate 90° clockwise after it" in info.rotation_note
    assert "160x96 stored, frames turned to 160x96" in info.rotation_note


def test_stream_rotate_gives_turned_size(tmp_path: Path) -> None:
    pytest.importorskip("mediapipe")
    plain, _ = _tagged_clip(tmp_path)
    res = extract_landmarks(plain, rotate=270)
    assert (res.width, res.height, res.n_frames) == (96, 160, 3)
    with pytest.raises(ValueError, match="--rotate"):
        LandmarkStream(plain, rotate=30)


# ---------------------------------------------------------------------------------------------------------------
# the shipped .task bundles (physiopose/data/models, scripts/build_task_bundles.py)
# ---------------------------------------------------------------------------------------------------------------
def _sums() -> dict[str, str]:
    lines = (capture.MODELS_DIR / "SHA256SUMS").read_text(encoding="utf-8").splitlines()
    return {name: digest for digest, name in (ln.split() for ln in lines if ln.strip())}


def _bundles() -> list[Path]:
    """The bundles of this installation: lite and full (package data), heavy if physiopose[heavy] is installed."""
    found = sorted(capture.MODELS_DIR.glob("*.task"))
    heavy = capture._heavy_package_task()
    return found + ([heavy] if heavy is not None else [])


def test_every_bundle_has_its_recorded_hash() -> None:
    import hashlib

    sums = _sums()
    assert sorted(sums) == [f"pose_landmarker_{n}.task" for n in ("full", "heavy", "lite")]
    assert [p.name for p in sorted(capture.MODELS_DIR.glob("*.task"))] == [
        "pose_landmarker_full.task",
        "pose_landmarker_lite.task",
    ]
    for path in _bundles():
        assert hashlib.sha256(path.read_bytes()).hexdigest() == sums[path.name], path


def test_bundles_are_reproducible_zips() -> None:
    """What the build script writes: the detector and one landmark network, stored, fixed time stamps."""
    for path in _bundles():
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
            assert [i.filename for i in infos] == ["pose_detector.tflite", "pose_landmarks_detector.tflite"]
            assert all(i.compress_type == zipfile.ZIP_STORED and i.date_time == (1980, 1, 1, 0, 0, 0) for i in infos)
            assert z.testzip() is None


def test_the_three_bundles_share_one_detector() -> None:
    detectors = set()
    for path in _bundles():
        with zipfile.ZipFile(path) as z:
            detectors.add(z.read("pose_detector.tflite"))
    assert len(detectors) == 1


def test_bundled_model_by_name() -> None:
    assert capture.bundled_model() == capture.MODELS_DIR / "pose_landmarker_full.task"
    assert capture.bundled_model("lite").name == "pose_landmarker_lite.task"
    with pytest.raises(ValueError, match="one of"):
        capture.bundled_model("enormous")


def test_a_damaged_bundle_is_refused_with_its_name(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    shutil.copyfile(capture.MODELS_DIR / "SHA256SUMS", tmp_path / "SHA256SUMS")
    data = bytearray((capture.MODELS_DIR / "pose_landmarker_lite.task").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "pose_landmarker_lite.task").write_bytes(bytes(data))
    monkeypatch.setattr(capture, "MODELS_DIR", tmp_path)
    monkeypatch.setattr(capture, "_VERIFIED", {})
    with pytest.raises(RuntimeError, match=r"pose_landmarker_lite\.task: SHA-256 .* is not the recorded"):
        capture.bundled_model("lite")


def test_a_bundle_not_shipped_names_the_ones_that_are(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    shutil.copyfile(capture.MODELS_DIR / "SHA256SUMS", tmp_path / "SHA256SUMS")
    shutil.copyfile(capture.MODELS_DIR / "pose_landmarker_lite.task", tmp_path / "pose_landmarker_lite.task")
    monkeypatch.setattr(capture, "MODELS_DIR", tmp_path)
    monkeypatch.setattr(capture, "_heavy_package_task", lambda: None)
    with pytest.raises(
        FileNotFoundError, match=r"heavy pose model is not in this .*physiopose\[heavy\].*pose_landmarker_lite"
    ):
        capture.bundled_model("heavy")
    with pytest.raises(FileNotFoundError, match=r"full pose model is not in this installation; shipped: pose_landm"):
        capture.bundled_model("full")


# ---------------------------------------------------------------------------------------------------------------
# the clock MediaPipe is given (capture.CLOCKS)
# ---------------------------------------------------------------------------------------------------------------
def test_unknown_clock_is_refused(clip: Path) -> None:
    pytest.importorskip("mediapipe")
    with pytest.raises(ValueError, match=r"clock must be one of \['legacy', 'container'\]"):
        extract_landmarks(clip, clock="wall")


def test_the_clocks_agree_on_a_30_fps_video(clip: Path, result: LandmarkSequence) -> None:
    """At 30 frames/s the container's time stamps are the legacy clock's: the same landmarks."""
    res = extract_landmarks(clip, clock="container")
    assert res.model == result.model + ":clock=container"
    np.testing.assert_array_equal(res.normalized, result.normalized)
    np.testing.assert_array_equal(res.time_s, result.time_s)


@pytest.fixture(scope="module")
def clip_60fps(clip: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The clip's frames written at 60 frames/s."""
    cv2 = pytest.importorskip("cv2")
    path = tmp_path_factory.mktemp("clip60") / "clip60.mp4"
    vw = _writer(path, 60.0, SIZE)
    cap = cv2.VideoCapture(str(clip))
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        vw.write(frame)
    cap.release()
    vw.release()
    return path


def test_at_60_fps_the_clocks_differ_but_the_times_are_the_containers(clip_60fps: Path) -> None:
    pytest.importorskip("mediapipe")
    legacy = extract_landmarks(clip_60fps)
    container = extract_landmarks(clip_60fps, clock="container")
    n = N_BLACK + N_PERSON
    for res in (legacy, container):
        np.testing.assert_allclose(res.time_s, np.arange(n) / 60.0, atol=2e-3)  # time_s: the container's
    both = legacy.detected & container.detected
    assert both.sum() > 10
    # the smoothing filter saw the motion at half the speed with the legacy clock: other (close) landmarks
    diff = np.abs(legacy.normalized[both, :, :2] - container.normalized[both, :, :2])
    assert diff.max() > 0 and np.median(diff) < 0.01
