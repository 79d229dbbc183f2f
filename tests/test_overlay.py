"""overlay.mp4: drawing and writing."""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from physiopose import overlay, refine_sequence  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402


@pytest.fixture(scope="module")
def rec():
    return synthetic_recording(n_frames=30, fps=30.0, seed=5)


@pytest.fixture(scope="module")
def refined(rec):
    return refine_sequence(rec.normalized, rec.world, rec.visibility, fps=rec.fps, camera=rec.camera)


def _blank_video(path, n, w, h, fps=30.0):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for i in range(n):
        img = np.full((h, w, 3), 40, np.uint8)
        cv2.putText(img, str(i), (10, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 1, (200, 200, 200), 2)
        vw.write(img)
    vw.release()
    return path


def test_project_refined_matches_blazepose_2d(rec, refined):
    proj = overlay.project_refined(refined.camera_frame, rec.camera)
    assert proj.shape == (30, 33, 2)
    # the refined skeleton reprojects close to the 2D landmarks it was fitted to (joints only)
    from physiopose.engine.skeleton import JOINTS

    err = np.linalg.norm(
        (proj[:, JOINTS] - rec.normalized[:, JOINTS, :2]) * [rec.camera.width, rec.camera.height], axis=-1
    )
    assert np.median(err) < 0.05 * rec.camera.height
    nan = overlay.project_refined(np.full((2, 33, 3), np.nan), rec.camera)
    assert np.isnan(nan).all()


def test_draw_frame_draws_both_skeletons_and_angles(rec, refined):
    h, w = rec.camera.height, rec.camera.width
    proj = overlay.project_refined(refined.camera_frame, rec.camera)
    angles = {k: float(v[10]) for k, v in refined.angles.items()}
    base = np.zeros((h, w, 3), np.uint8)
    only_2d = overlay.draw_frame(base.copy(), rec.normalized[10], rec.visibility[10], None, legend=False)
    both = overlay.draw_frame(base.copy(), rec.normalized[10], rec.visibility[10], proj[10], angles, 0.33)
    assert only_2d.any() and (both != only_2d).any()
    # BlazePose lines in cyan, refined in orange
    assert (np.all(only_2d == overlay.BLAZE_COLOUR, axis=-1)).sum() > 50
    assert (np.all(both == overlay.REFINED_RIGHT, axis=-1) | np.all(both == overlay.REFINED_LEFT, axis=-1)).sum() > 50
    no_angles = overlay.draw_frame(base.copy(), rec.normalized[10], rec.visibility[10], proj[10], None, 0.33)
    assert (both != no_angles).sum() > 100  # the angle labels


def test_draw_frame_without_person_draws_only_legend():
    img = np.zeros((240, 320, 3), np.uint8)
    nan = np.full((33, 3), np.nan)
    out = overlay.draw_frame(
        img.copy(), nan, np.full(33, np.nan), nan[:, :2], {"left_elbow_flexion": np.nan}, legend=False
    )
    assert not out.any()
    assert overlay.draw_frame(img.copy(), None, None, None, None, 1.0).any()  # the legend


def test_write_overlay_frame_count(rec, refined, tmp_path):
    video = _blank_video(tmp_path / "in.mp4", 30, rec.camera.width, rec.camera.height)
    ticks = []
    n = overlay.write_overlay(
        video,
        tmp_path / "overlay.mp4",
        rec.normalized,
        rec.visibility,
        refined.camera_frame,
        rec.camera,
        refined.angles,
        fps=30.0,
        time_s=np.arange(30) / 30,
        on_frame=lambda: ticks.append(1),
    )
    assert n == 30 and len(ticks) == 30
    cap = cv2.VideoCapture(str(tmp_path / "overlay.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 30
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 30
    assert cap.get(cv2.CAP_PROP_FRAME_WIDTH) == rec.camera.width
    cap.release()
    n = overlay.write_overlay(
        video,
        tmp_path / "short.mp4",
        rec.normalized,
        rec.visibility,
        refined.camera_frame,
        rec.camera,
        refined.angles,
        max_frames=12,
    )
    assert n == 12


def test_write_overlay_errors(rec, refined, tmp_path):
    with pytest.raises(FileNotFoundError):
        overlay.write_overlay(
            tmp_path / "missing.mp4",
            tmp_path / "o.mp4",
            rec.normalized,
            rec.visibility,
            refined.camera_frame,
            rec.camera,
        )
    (tmp_path / "bad.mp4").write_bytes(b"nope" * 100)
    with pytest.raises(ValueError):
        overlay.write_overlay(
            tmp_path / "bad.mp4", tmp_path / "o.mp4", rec.normalized, rec.visibility, refined.camera_frame, rec.camera
        )
