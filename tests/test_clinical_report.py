"""Report figures and the single-file report.html."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from physiopose import ANGLE_NAMES, body_angles, runner  # noqa: E402
from physiopose import clinical_report as report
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
    assert len(images) == 5  # angles, angle definitions, bones, ratios, skeletons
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


# ---------------------------------------------------------------------------------------------------------------
# what a clinician reads (issue 24): quality box, range of motion, definitions, the PDF
# ---------------------------------------------------------------------------------------------------------------
POPPLER_MISSING = "pdftotext/pdftoppm (Debian poppler-utils) not installed"


def _poppler() -> None:
    import os
    import shutil

    if shutil.which("pdftotext") and shutil.which("pdftoppm"):
        return
    if os.environ.get("CI"):
        pytest.fail(POPPLER_MISSING)
    pytest.skip(POPPLER_MISSING)


@pytest.fixture(scope="module")
def flagged_summary(run_data, tmp_path_factory):
    """The synthetic run with a printed warning, a participant, and its summary."""
    run_data.warnings = ["several people in view at once (frames 20-30)"]
    run_data.participant = "P-017"
    return runner.summary_dict(run_data, tmp_path_factory.mktemp("s"), ["report.html"])


def test_summary_range_of_motion_is_that_of_the_refined_angles(run_data, flagged_summary):
    t, ang = run_data.data.time_s, run_data.result.angles["left_knee_flexion"]
    rom = flagged_summary["summary"]["range_of_motion"]["left_knee_flexion"]
    assert rom["min_deg"] == pytest.approx(np.nanmin(ang)) and rom["max_deg"] == pytest.approx(np.nanmax(ang))
    assert rom["max_frame"] == int(np.nanargmax(ang)) and rom["max_time_s"] == pytest.approx(t[rom["max_frame"]])
    assert set(flagged_summary["summary"]["asymmetry"]) == {"elbow_flexion", "shoulder_elevation", "knee_flexion",
                                                           "hip_flexion"}  # fmt: skip
    assert flagged_summary["warnings"] == ["several people in view at once (frames 20-30)"]


def test_summary_quality_counts_the_gap(flagged_summary):
    q = flagged_summary["quality"]
    assert q["frames"] == 45 and q["flags"]["no_person"]["ranges"] == [[10, 14]]
    assert q["frames_ok"] <= 40


def test_angles_table_quality_columns(run_data):
    df = runner.angles_table(run_data)
    assert list(df.columns[-4:]) == list(runner.QUALITY_COLUMNS)
    assert (df["quality"].iloc[10:15] == "no_person").all()
    assert df["ray_residual_mm"].iloc[10:15].isna().all() and df["ray_residual_mm"].iloc[:10].notna().all()
    assert df["visibility"].between(0, 1).iloc[:10].all()


def test_report_top_has_the_trust_box_and_the_range_of_motion(run_data, flagged_summary):
    page = report.render_html(flagged_summary, report.report_figures(run_data, flagged_summary))
    assert page.index("How far to trust this") < page.index("frames with a person")  # at the top
    assert "several people in view at once (frames 20-30)" in page
    assert "no person [no_person]: 5 frames, 10–14 (0.33–0.47 s)" in page
    assert "participant P-017" in page
    assert "Range of motion and repetitions" in page and "symmetry index" in page
    assert "Humerothoracic elevation" in page  # the angle definitions
    rows = report.rom_rows(flagged_summary)
    assert [r[0] for r in rows] == [n.replace("_", " ") for n in ANGLE_NAMES]


def test_angles_figure_shades_flagged_frames(run_data):
    d, r = run_data.data, run_data.result
    flags = {"several_people": np.arange(45) >= 30, "off_ray": np.zeros(45, bool)}
    fig = report.angles_figure(d.time_s, body_angles(d.world), r.angles, d.detected, flags, {"left_knee_flexion": [5]})
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "several people in view" in labels and "repetition peak" in labels and "no person" in labels
    assert "doubtful frames (quality flags)" not in labels  # nothing flagged as doubtful


def _pdf_text(path) -> str:
    import subprocess

    return subprocess.run(["pdftotext", "-layout", str(path), "-"], check=True, capture_output=True, text=True).stdout


def test_pdf_text_and_pages(run_data, flagged_summary, tmp_path):
    import subprocess

    _poppler()
    pdf = report.write_pdf(tmp_path / "report.pdf", flagged_summary, runner.angles_table(run_data))
    text = _pdf_text(pdf)
    for needle in ("physiopose session report", "Participant: P-017", "How far to trust this",
                   "Warning: several people in view at once (frames 20-30)", "Range of motion and repetitions",
                   "left knee flexion", "right shoulder elevation", "symmetry index", "What the angles measure",
                   "Humerothoracic elevation", "page 3"):  # fmt: skip
        assert needle in text, needle
    subprocess.run(["pdftoppm", "-r", "40", "-png", str(pdf), str(tmp_path / "page")], check=True)
    pages = sorted(tmp_path.glob("page-*.png"))
    assert len(pages) == 3
    for p in pages:
        w, h = _png_size(p.read_bytes())
        assert h / w == pytest.approx(11.69 / 8.27, rel=0.02)  # A4 portrait


def test_write_run_pdf_from_a_run_folder(run_data, flagged_summary, tmp_path):
    import json

    _poppler()
    runner.angles_table(run_data).to_csv(tmp_path / "angles.csv", index=False)
    (tmp_path / "summary.json").write_text(json.dumps(flagged_summary))
    out = report.write_run_pdf(tmp_path)
    assert out == tmp_path / "report.pdf" and "Participant: P-017" in _pdf_text(out)
    assert "report.pdf" in json.loads((tmp_path / "summary.json").read_text())["outputs"]["files"]
    with pytest.raises(ValueError, match="already exists; give --overwrite"):
        report.write_run_pdf(tmp_path)
    assert report.write_run_pdf(tmp_path, overwrite=True) == out
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary file left


def test_write_run_pdf_refuses_a_folder_without_a_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="no summary.json"):
        report.write_run_pdf(tmp_path)
    with pytest.raises(FileNotFoundError, match="run folder not found"):
        report.write_run_pdf(tmp_path / "nope")


def test_angle_definitions_cover_every_angle():
    from physiopose.engine.angles import angle_definition

    for name in ANGLE_NAMES:
        assert "0°" in angle_definition(name)
    with pytest.raises(ValueError, match="unknown body angle"):
        angle_definition("left_wrist_flexion")


def test_unflagged_range_leaves_out_the_doubtful_frames(run_data):
    q = runner.frame_quality(run_data)
    q.flags[20] = ["off_ray"]  # a doubtful frame at the angle's maximum ...
    ang = run_data.result.angles["right_elbow_flexion"].copy()
    run_data.result.angles["right_elbow_flexion"][20] = 179.0
    try:
        got = runner.unflagged_range_of_motion(run_data, q)
    finally:
        run_data.result.angles["right_elbow_flexion"][:] = ang
    rom = got["range_of_motion_unflagged"]["right_elbow_flexion"]
    keep = np.array([not f for f in q.flags])  # the synthetic run has no other flag than the gap's no_person
    assert rom["max_deg"] == pytest.approx(np.nanmax(ang[keep])) and rom["max_frame"] != 20  # ... is left out
    assert got["unflagged_frames"] == int(keep.sum()) == 39


def test_report_lists_each_repetition_peak():
    summary = {"summary": {"repetitions": {"left_knee_flexion": {"count": 2, "peak_times_s": [1.0, 3.0],
                                                                 "peak_deg": [100.4, 98.6]}}}}  # fmt: skip
    assert report.repetition_lines(summary) == ["left knee flexion: 1.00 s: 100°, 3.00 s: 99°"]
