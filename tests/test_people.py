"""Changes of the tracked person (issue 9): found, reported, refined apart, and chosen with --person/--frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mediapipe")
pytest.importorskip("cv2")
pd = pytest.importorskip("pandas")
typer_testing = pytest.importorskip("typer.testing")

from physiopose import cli, people, runner  # noqa: E402
from physiopose import io as pio  # noqa: E402

SPORTS2D = Path("/work/shared/data/sports2d-demo/demo.mp4")
CliRunner = typer_testing.CliRunner
# what a viewer sees in the Sports2D demo (issue 9): the man on the box, a woman leaving at the left edge, a man
# crouching on the right; the frames as MediaPipe's Tasks API tracker (full model) follows them (mediapipe
# 0.10.21's legacy solutions.pose gave 3-168, 170-200, 202-226: each change two frames apart)
EXPECTED = [(3, 166), (168, 201), (203, 226)]


def invoke(*args):
    return CliRunner().invoke(cli.app, [str(a) for a in args], catch_exceptions=False)


def _lines(text: str, prefix: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.startswith(prefix)]


@pytest.fixture(scope="module")
def sports2d(tmp_path_factory) -> Path:
    """BlazePose landmarks of the whole Sports2D demo (230 frames, 1768x994)."""
    if not SPORTS2D.is_file():
        pytest.skip(f"shared recording missing: {SPORTS2D}")
    lm = tmp_path_factory.mktemp("lm") / "sports2d.parquet"
    res = invoke("extract", SPORTS2D, "-o", lm)
    assert res.exit_code == 0, res.output
    return lm


@pytest.fixture(scope="module")
def sports2d_run(sports2d, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "all"
    res = invoke("refine", sports2d, "-o", out, "--no-report", "-q")
    assert res.exit_code == 0, res.output
    return out, res


def _frames_with_person(run_dir: Path) -> np.ndarray:
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    return np.flatnonzero(np.isfinite(seq.refined[:, 0, 0]))


def test_person_segments_of_sports2d_demo(sports2d):
    seq = pio.read_landmarks(sports2d)
    segs = people.person_segments(seq.normalized, seq.width, seq.height)
    assert len(segs) == 3
    for seg, (first, last) in zip(segs, EXPECTED, strict=True):
        assert abs(seg.first_frame - first) <= 3 and abs(seg.last_frame - last) <= 3
    assert segs[1].hip[0] < 0.2 < 0.6 < segs[2].hip[0]  # the woman at the left edge, the crouching man right


def test_person_change_warned_in_one_line(sports2d_run):
    _, res = sports2d_run
    warnings = _lines(res.stderr, "physiopose: warning: ")
    assert len(warnings) == 1
    assert "person 1 frames 168-201" in warnings[0] and "--person" in warnings[0]


def test_person_segments_in_summary(sports2d_run):
    out, _ = sports2d_run
    s = json.loads((out / "summary.json").read_text())["people"]
    assert [tuple(seg["frames"]) for seg in s["segments"]] == EXPECTED
    assert s["refined_separately"] is True
    assert s["bone_ratios_person"] == 0  # the person with the most frames


def test_each_person_refined_apart(sports2d_run, sports2d, tmp_path):
    """Bone ratios restart at a person change: person 1 refined within the whole run equals person 1 alone."""
    out, _ = sports2d_run
    res = invoke("refine", sports2d, "-o", tmp_path / "one", "--frames", "168:202", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    whole = pd.read_csv(out / "bones.csv").iloc[168:202]
    alone = pd.read_csv(tmp_path / "one" / "bones.csv").iloc[168:202]
    ratio_cols = [c for c in whole.columns if c.startswith("ratio_")]
    np.testing.assert_allclose(whole[ratio_cols].to_numpy(), alone[ratio_cols].to_numpy(), rtol=0, atol=1e-9)


def test_person_chosen_by_position(sports2d, tmp_path):
    res = invoke("refine", sports2d, "-o", tmp_path / "p", "--person", "0.1,0.75", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    kept = _frames_with_person(tmp_path / "p")
    assert kept.min() >= EXPECTED[1][0] - 3 and kept.max() <= EXPECTED[1][1] + 3
    seq = pio.read_landmarks(tmp_path / "p" / "landmarks.parquet")
    hip_x = 0.5 * (seq.normalized[kept, 23, 0] + seq.normalized[kept, 24, 0])
    assert np.median(hip_x) < 0.2  # where the woman walks (left edge)
    sel = json.loads((tmp_path / "p" / "summary.json").read_text())["people"]["selection"]
    assert sel["person_id"] == 1 and len(_lines(res.stderr, "physiopose: warning: ")) == 0


def test_person_chosen_by_id(sports2d, tmp_path):
    res = invoke("refine", sports2d, "-o", tmp_path / "p", "--person", "2", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    kept = _frames_with_person(tmp_path / "p")
    assert kept.min() >= EXPECTED[2][0] - 3 and kept.max() <= EXPECTED[2][1] + 3


def test_unknown_person_lists_people(sports2d, tmp_path):
    res = invoke("refine", sports2d, "-o", tmp_path / "p", "--person", "7")
    assert res.exit_code == 1
    (line,) = _lines(res.stderr, "physiopose: error: ")
    assert "0: frames 3-166" in line
    assert not (tmp_path / "p").exists()


def test_bad_person_refused_before_blazepose(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("BlazePose ran before the options were checked")

    monkeypatch.setattr(runner, "extract_video", fail)
    res = invoke("run", runner.bundled_demo(), "-o", tmp_path / "out", "--person", "tallest")
    assert res.exit_code == 1
    assert "--person" in _lines(res.stderr, "physiopose: error: ")[0]


def test_one_person_is_one_segment():
    """A person walking steadily (no jump, no size change) is one segment."""
    T = 50
    norm = np.zeros((T, 33, 3))
    x = np.linspace(0.3, 0.7, T)[:, None]
    norm[:, :, 0] = x
    norm[:, :, 1] = 0.5
    norm[:, [11, 12], 1] = 0.3  # shoulders above the hips: torso 0.2 of the height
    norm[20:23] = np.nan  # a short loss of detection
    segs = people.person_segments(norm, 640, 360)
    assert len(segs) == 1 and (segs[0].first_frame, segs[0].last_frame) == (0, T - 1)


# --------------------------------------------------------------------------------------------------------------
# two people in view at once (Pose2Sim's two-person recording: the woman in front at the bottom right, the man
# on the walkway behind her, up and left; checked on the frames and on the thumbnails of `physiopose people`)
# --------------------------------------------------------------------------------------------------------------
TWO = Path("/work/shared/data/pose2sim-multi/cam01.mp4")
WOMAN, MAN = (0.67, 0.69), (0.42, 0.41)  # where each one's hip mid-point is in the image (fractions)


def _median_hip(run_dir: Path) -> np.ndarray:
    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    hip = 0.5 * (seq.normalized[:, 23, :2] + seq.normalized[:, 24, :2])
    return np.nanmedian(hip, axis=0)


@pytest.mark.skipif(not TWO.is_file(), reason="shared two-person recording missing")
def test_several_people_in_view_warned(tmp_path):
    res = invoke("run", TWO, "-o", tmp_path / "out", "--no-overlay", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    (line,) = _lines(res.stderr, "physiopose: warning: ")
    assert "several people in view" in line and "--person" in line
    in_view = json.loads((tmp_path / "out" / "summary.json").read_text())["people"]["in_view"]
    assert len(in_view["tracks"]) == 2
    (a, b) = in_view["several_in_view_frames"][0]
    assert a < 20 and b > 75  # the man behind is found from about frame 8 to 85


@pytest.mark.skipif(not TWO.is_file(), reason="shared two-person recording missing")
@pytest.mark.parametrize("who", ["woman", "man"])
def test_person_choice_measures_that_person(who, tmp_path):
    where = WOMAN if who == "woman" else MAN
    res = invoke("run", TWO, "-o", tmp_path / who, "--person", f"{where[0]},{where[1]}", "--no-overlay", "--no-report")
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(_median_hip(tmp_path / who), where, atol=0.05)
    sel = json.loads((tmp_path / who / "summary.json").read_text())["people"]["selection"]
    assert sel["person_id"] == (0 if who == "woman" else 1)


@pytest.mark.skipif(not TWO.is_file(), reason="shared two-person recording missing")
def test_people_command_lists_both(tmp_path):
    res = invoke("people", TWO, "--max-frames", "40", "-o", tmp_path / "people.json")
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("person ")]
    assert len(lines) == 2 and "hip at x,y 0.6" in lines[0] and "hip at x,y 0.4" in lines[1]
    doc = json.loads((tmp_path / "people.json").read_text())
    assert [t["id"] for t in doc["tracks"]] == [0, 1]


# --------------------------------------------------------------------------------------------------------------
# --all-people: each person refined apart into OUT/person-<id>/; the person column; the people page
# --------------------------------------------------------------------------------------------------------------
N_ALL = 30


@pytest.fixture(scope="module")
def all_people_run(tmp_path_factory) -> Path:
    if not TWO.is_file():
        pytest.skip("shared two-person recording missing")
    out = tmp_path_factory.mktemp("all") / "out"
    res = invoke("run", TWO, "-o", out, "--all-people", "--max-frames", N_ALL, "--no-overlay", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    assert res.stdout.strip().splitlines()[-1] == f"outputs in {out}/: person-0/, person-1/, summary.json"
    return out


def test_all_people_one_folder_each(all_people_run):
    out = all_people_run
    assert sorted(p.name for p in out.iterdir()) == ["person-0", "person-1", "summary.json"]
    top = json.loads((out / "summary.json").read_text())
    runs = top["people"]["runs"]
    assert [r["id"] for r in runs] == [0, 1] and [r["folder"] for r in runs] == ["person-0", "person-1"]
    assert runs[0]["frames"] == [0, N_ALL - 1] and 4 <= runs[1]["frames"][0] <= 15  # the man is found later
    assert top["input"]["frames"] == N_ALL and len(top["people"]["in_view"]["tracks"]) == 2
    for pid, where in ((0, WOMAN), (1, MAN)):  # each folder measures the person standing there
        folder = out / f"person-{pid}"
        np.testing.assert_allclose(_median_hip(folder), where, atol=0.05)
        s = json.loads((folder / "summary.json").read_text())
        assert s["people"]["selection"]["person_id"] == pid and s["outputs"]["dir"] == str(folder)
        assert sorted(p.name for p in folder.iterdir()) == sorted(s["outputs"]["files"])
    ratios = [json.loads((out / f"person-{i}" / "bone_ratios.json").read_text()) for i in (0, 1)]
    assert ratios[0] != ratios[1]  # own bone ratios


def test_all_people_person_column(all_people_run):
    for pid in (0, 1):
        folder = all_people_run / f"person-{pid}"
        seen = _frames_with_person(folder)
        for table in ("angles.csv", "bones.csv"):
            df = pd.read_csv(folder / table)
            assert df.columns[:3].tolist() == ["frame", "time_s", "person"]
            assert (df.loc[seen, "person"] == pid).all()
            assert df["person"].drop(index=seen).isna().all()


def test_all_people_refused_with_one_person_options(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("BlazePose ran before the options were checked")

    monkeypatch.setattr(runner, "extract_people", fail)
    for extra in (("--person", "0"), ("--participant", "p1"), ("--bone-ratios", tmp_path / "r.json")):
        res = invoke("run", runner.bundled_demo(), "-o", tmp_path / "out", "--all-people", *extra)
        assert res.exit_code == 1
        (line,) = _lines(res.stderr, "physiopose: error: ")
        assert "--all-people" in line and extra[0] in line


def test_refine_all_people_follows_the_changes_of_person(sports2d, tmp_path):
    """The Sports2D demo's three people in turn (single-person BlazePose): one folder each, each with its own
    frames only and its own bone ratios (equal to refining that person's frames alone)."""
    out = tmp_path / "all"
    res = invoke("refine", sports2d, "-o", out, "--all-people", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    runs = json.loads((out / "summary.json").read_text())["people"]["runs"]
    assert [tuple(r["frames"]) for r in runs] == EXPECTED
    for r, (first, last) in zip(runs, EXPECTED, strict=True):
        kept = _frames_with_person(out / r["folder"])
        assert kept.min() == first and kept.max() == last
        df = pd.read_csv(out / r["folder"] / "angles.csv")
        assert set(df["person"].dropna().astype(int)) == {r["id"]}
    res = invoke("refine", sports2d, "-o", tmp_path / "one", "--frames", "168:202", "--no-report", "-q")
    assert res.exit_code == 0, res.output
    alone = json.loads((tmp_path / "one" / "bone_ratios.json").read_text())
    assert json.loads((out / "person-1" / "bone_ratios.json").read_text()) == alone


def test_person_column_follows_the_changes(sports2d_run):
    out, _ = sports2d_run
    df = pd.read_csv(out / "angles.csv")
    seen = _frames_with_person(out)
    for pid, (first, last) in enumerate(EXPECTED):
        rows = seen[(seen >= first) & (seen <= last)]
        assert (df.loc[rows, "person"] == pid).all()
    assert df["person"].drop(index=seen).isna().all()


@pytest.mark.skipif(not TWO.is_file(), reason="shared two-person recording missing")
def test_people_page_has_a_thumbnail_of_each(tmp_path):
    """`physiopose people -o people.html`: a row per person with a thumbnail cropped around that person (the
    crop's box holds the person's mean hip), id and frame range."""
    import base64
    import re

    cv2 = pytest.importorskip("cv2")
    page = tmp_path / "people.html"
    res = invoke("people", TWO, "--max-frames", 20, "-o", page)
    assert res.exit_code == 0, res.output
    html = page.read_text()
    thumbs = re.findall(r'alt="person (\d)" src="data:image/jpeg;base64,([A-Za-z0-9+/=]+)"', html)
    assert [t[0] for t in thumbs] == ["0", "1"]
    for _, b64 in thumbs:
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[0] == runner.THUMBNAIL_HEIGHT and img.shape[1] < img.shape[0]  # a standing person
    assert "<td>0</td><td>0–19</td>" in html and "--person 0.67" in html or "--person 0.7" in html
    found = runner.extract_people(TWO, max_frames=20)
    for track, where in zip(found.tracks, (WOMAN, MAN), strict=True):
        _, (x0, y0, x1, y1) = found.representative(track)
        assert x0 < where[0] < x1 and y0 < where[1] < y1


def test_people_output_suffix_checked_first(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "extract_people", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    res = invoke("people", runner.bundled_demo(), "-o", tmp_path / "people.txt")
    assert res.exit_code == 1
    assert "-o must end in .json or .html" in _lines(res.stderr, "physiopose: error: ")[0]
