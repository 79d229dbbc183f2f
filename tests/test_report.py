"""Report figures and the single-file report.html."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from physiopose import ANGLE_NAMES, body_angles, report, runner  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run_data():
    rec = synthetic_recording(n_frames=45, fps=30.0, seed=7)
    n, w, v = rec.normalized.copy(), rec.world.copy(), rec.visibility.copy()
    n[10:15] = np.nan  # a gap without a person
    w[10:15] = np.nan
    t = np.arange(45) / 30.0
    data = runner.LandmarkData(
        t, n, w, v, fps=30.0, width=rec.camera.width, height=rec.camera.height, model="synthetic",
        source="synthetic.mp4", kind="landmarks",
    )  # fmt: skip
    cam, info = runner.make_camera(rec.camera.width, rec.camera.height)
    return runner.refine_landmarks(data, cam, camera_info=info, progress=False)


def _png_size(png: bytes) -> tuple[int, int]:
    assert png.startswith(PNG)
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def test_angles_figure(run_data):
    d, r = run_data.data, run_data.result
    fig = report.angles_figure(d.time_s, body_angles(d.world), r.angles, d.detected)
    titles = [ax.get_title() for ax in fig.axes]
    assert "left elbow flexion" in titles and "right knee flexion" in titles and len(titles) == 8
    w, h = _png_size(report.figure_png(fig))
    assert w > 1000 and h > 800  # large enough to read 8 panels


def test_bones_figure_titles_give_jitter(run_data):
    d, r = run_data.data, run_data.result
    fig = report.bones_figure(d.time_s, d.world, r.world, d.detected)
    titles = [ax.get_title() for ax in fig.axes]
    assert len(titles) == 8 and all("SD" in t and "mm" in t for t in titles)
    assert _png_size(report.figure_png(fig))[0] > 1000


def test_ratios_and_skeleton_figures(run_data):
    d, r = run_data.data, run_data.result
    _png_size(report.figure_png(report.ratios_figure(d.time_s, r.ratio_history)))
    frames = report.pick_frames(d.detected, 4)
    assert len(frames) == 4 and all(d.detected[f] for f in frames) and frames == sorted(frames)
    fig = report.skeleton_figure(d.world, r.world, frames, d.time_s)
    assert len(fig.axes) == 4
    _png_size(report.figure_png(fig))


def test_pick_frames_edge_cases():
    assert report.pick_frames(np.zeros(5, bool)) == []
    assert report.pick_frames(np.array([False, True, False])) == [1]
    assert report.pick_frames(np.ones(100, bool), 3) == [0, 50, 99]


def test_write_report_single_file(run_data, tmp_path):
    summary = runner.summary_dict(run_data, tmp_path, ["report.html"])
    path = report.write_report(tmp_path / "report.html", run_data, summary)
    text = path.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) == 4
    for b64 in images:
        assert base64.b64decode(b64).startswith(PNG)
    assert 'src="http' not in text and "<script" not in text  # self-contained
    for name in ANGLE_NAMES:
        assert name.replace("_", " ") in text
    assert "synthetic.mp4" in text
    assert "frames with a person" in text and "40 (88.9 %)" in text


def test_summary_has_no_nan(run_data, tmp_path):
    import json

    summary = runner.summary_dict(run_data, tmp_path, [])
    json.dumps(summary, allow_nan=False)  # strict JSON (NaN → null)
    assert summary["summary"]["frames_with_person"] == 40
