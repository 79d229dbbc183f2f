"""``physiopose batch`` (physiopose.batch) against a real local Dask cluster (worker processes).

The inputs are short: two 6-frame cuts of the bundled demo clip (same file name, different folders), two landmark
files of 30 frames cut from data/landmarks/sports2d-demo, and one broken "video" (a text file)."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from importlib.metadata import PackageNotFoundError
from pathlib import Path

import numpy as np
import pytest

dd = pytest.importorskip("dask.distributed")
cv2 = pytest.importorskip("cv2")
pytest.importorskip("mediapipe")
from typer.testing import CliRunner  # noqa: E402

import physiopose  # noqa: E402
from physiopose import batch, runner  # noqa: E402
from physiopose import io as pio  # noqa: E402
from physiopose.cli import app  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLIP_FRAMES = 6
LANDMARK_FRAMES = 30
ALL_PEOPLE_FRAMES = 30


def _clip(path: Path, n: int) -> Path:
    """The first ``n`` frames of the bundled demo as an mp4."""
    cap = cv2.VideoCapture(str(runner.bundled_demo()))
    fps, w, h = (
        cap.get(cv2.CAP_PROP_FPS),
        int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for _ in range(n):
        ok, frame = cap.read()
        assert ok
        vw.write(frame)
    vw.release()
    cap.release()
    return path


def _landmarks(path: Path, start: int, n: int) -> Path:
    d = np.load(ROOT / "data" / "landmarks" / "sports2d-demo" / "demo.npz")
    rows = slice(start, start + n)
    seq = pio.LandmarkSequence(
        time_s=d["time_s"][rows] - d["time_s"][start],
        normalized=d["normalized"][rows].astype(float),
        world=d["world"][rows].astype(float),
        visibility=d["visibility"][rows].astype(float),
    )
    w, h = int(d["width"]), int(d["height"])
    return pio.write_landmarks(path, seq, width=w, height=h, fps=float(d["fps"]))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    """inputs/a/clip.mp4, inputs/b/clip.mp4, inputs/b/walk.csv, inputs/c/walk.parquet, inputs/broken.mp4."""
    root = tmp_path_factory.mktemp("inputs")
    _clip(root / "a" / "clip.mp4", CLIP_FRAMES)
    _clip(root / "b" / "clip.mp4", CLIP_FRAMES)
    _landmarks(root / "b" / "walk.csv", 0, LANDMARK_FRAMES)
    _landmarks(root / "c" / "walk.parquet", 100, LANDMARK_FRAMES)
    (root / "broken.mp4").write_text("not a video\n", encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def cluster():
    """A real local Dask cluster: one worker process, one thread (as `physiopose batch` starts them)."""
    with dd.LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        scheduler_kwargs={"dashboard": False},
        silence_logs=logging.ERROR,
    ) as c:
        yield c


def _invoke(*args: str):
    return CliRunner().invoke(app, ["batch", *args])


@pytest.fixture(scope="module")
def first_batch(inputs, cluster, tmp_path_factory):
    """The batch of the whole inputs folder on the cluster (through the CLI), once for the module."""
    out = tmp_path_factory.mktemp("batch") / "out"
    res = _invoke(str(inputs), "-o", str(out), "--scheduler", cluster.scheduler_address, "--no-report")
    return res, out


def _by_name(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "batch.csv", encoding="utf-8", newline="") as fh:
        return {Path(r["input"]).name + ("@" + Path(r["input"]).parent.name): r for r in csv.DictReader(fh)}


def test_broken_input_reported_in_one_line_and_the_others_done(first_batch, inputs):
    res, out = first_batch
    assert res.exit_code == 1
    lines = res.output.strip().splitlines()
    errors = [ln for ln in lines if ln.startswith("physiopose: error:")]
    assert errors == [  # the path said once (the command's error names it already)
        f"physiopose: error: not a readable video file (OpenCV could not open it): {inputs / 'broken.mp4'}"
    ]
    assert lines[0] == (
        "physiopose: batch of 5 inputs: 0 finished earlier, 5 to run on 1 worker (a line as each one finishes)"
    )
    progress = [ln for ln in lines if ln.startswith("physiopose: [")]
    assert [ln.split("]")[0] for ln in progress] == [f"physiopose: [{k}/5" for k in range(1, 6)]
    assert sum(": done, " in ln for ln in progress) == 4 and sum(": failed" in ln for ln in progress) == 1
    # the workers' progress, as run shows it on a terminal: BlazePose and the refinement per input
    assert f"physiopose: clip.mp4: BlazePose 0/{CLIP_FRAMES} frames" in lines
    assert f"physiopose: clip.mp4: Refinement {CLIP_FRAMES}/{CLIP_FRAMES} frames" in lines
    assert f"physiopose: walk.csv: Refinement {LANDMARK_FRAMES}/{LANDMARK_FRAMES} frames" in lines
    assert "Traceback" not in res.output
    assert lines[-1].startswith("batch: 5 inputs: 4 done, 0 skipped (finished earlier), 1 failed;")
    log = (out / "batch.log").read_text(encoding="utf-8")
    assert "Traceback (most recent call last)" in log and "broken.mp4" in log
    rows = _by_name(out)
    assert {k: r["status"] for k, r in rows.items()} == {
        "broken.mp4@" + inputs.name: "failed",
        "clip.mp4@a": "done",
        "clip.mp4@b": "done",
        "walk.csv@b": "done",
        "walk.parquet@c": "done",
    }
    assert rows["broken.mp4@" + inputs.name]["output"] == ""
    assert not (out / "broken").exists()


def test_each_input_gets_the_outputs_of_run_or_refine_in_a_unique_folder(first_batch):
    _, out = first_batch
    rows = _by_name(out)
    # two clip.mp4 in a/ and b/: their parent folder tells them apart; walk.csv/walk.parquet likewise
    assert sorted(Path(r["output"]).name for r in rows.values() if r["output"]) == [
        "clip@a",
        "clip@b",
        "walk@b",
        "walk@c",
    ]
    for name in ("clip@a", "clip@b"):
        files = sorted(p.name for p in (out / name).iterdir())
        expected = set(runner.OUTPUT_FILES) - {"report.html"}  # --no-report passed through
        assert set(files) == expected
    assert set(p.name for p in (out / "walk@b").iterdir()) == set(runner.OUTPUT_FILES) - {"report.html", "overlay.mp4"}
    assert [p.name for p in out.iterdir() if p.name.startswith(runner.STAGING_PREFIX)] == []


def test_summary_table_values(first_batch):
    _, out = first_batch
    rows = _by_name(out)
    assert int(rows["clip.mp4@a"]["frames"]) == CLIP_FRAMES  # the frames written into the cut
    assert int(rows["walk.csv@b"]["frames"]) == LANDMARK_FRAMES
    assert int(rows["walk.parquet@c"]["frames"]) == LANDMARK_FRAMES
    for key in ("clip.mp4@a", "clip.mp4@b", "walk.csv@b", "walk.parquet@c"):
        r = rows[key]
        summary = json.loads((Path(r["output"]) / "summary.json").read_text(encoding="utf-8"))
        s = summary["summary"]
        assert summary["input"]["path"] == r["input"]
        assert int(r["frames_with_person"]) == s["frames_with_person"]
        assert float(r["duration_s"]) == pytest.approx(s["duration_s"], rel=1e-5)
        v = s["bone_length_variance_mm2"]
        before, after = float(r["bone_length_variance_before_mm2"]), float(r["bone_length_variance_after_mm2"])
        assert before == pytest.approx(v["blazepose"]["mean"], rel=1e-5)
        assert after == pytest.approx(v["refined"]["mean"], rel=1e-5)
        assert after < before  # the refinement's point: fixed bone lengths
        assert int(r["people"]) >= 1
    # the landmark cut of 30 frames at the file's rate: 29 steps
    assert float(rows["walk.csv@b"]["duration_s"]) == pytest.approx(29 / 30, rel=1e-3)
    page = (out / "batch.html").read_text(encoding="utf-8")
    assert page.count("<tr>") == 6 and 'class="failed"' in page and 'href="clip@a/"' in page
    assert '<td class="notes">' in page


def test_input_lines_show_the_warnings_and_the_path_once():
    item = batch.BatchInput("/data/two.mp4", "video", "two")
    log = "physiopose: warning: several people in view at once (frames 57-117)\nphysiopose: note: x\n"
    row = {
        "status": "done",
        "wall_s": 12.34,
        "output": "/out/two",
        "frames": 120,
        "frames_with_person": 118,
        "log": log,
    }
    assert batch.input_lines(item, row, done=2, total=3) == [
        "physiopose: [2/3] two.mp4: done, 12.3 s -> /out/two (120 frames, 118 with a person)",
        "physiopose: warning: /data/two.mp4: several people in view at once (frames 57-117)",
    ]
    failed = {"status": "failed", "wall_s": 1.0, "output": "", "error": "/data/two.mp4: only 23 of the 100 frames"}
    assert (
        batch.input_lines(item, failed, done=3, total=3)[1]
        == "physiopose: error: /data/two.mp4: only 23 of the 100 frames"
    )
    failed["error"] = "no person detected"
    assert batch.input_lines(item, failed, done=3, total=3)[1] == "physiopose: error: /data/two.mp4: no person detected"


def test_html_links_each_report(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "report.html").write_text("x")
    for k in (0, 1):
        (tmp_path / "b" / f"person-{k}").mkdir(parents=True)
        (tmp_path / "b" / f"person-{k}" / "report.html").write_text("x")
    rows = [
        {"input": "/i/a.mp4", "kind": "video", "status": "done", "output": str(tmp_path / "a"), "notes": "n1 | n2"},
        {"input": "/i/b.mp4", "kind": "video", "status": "done", "output": str(tmp_path / "b")},
    ]
    batch.write_summary_html(tmp_path / "batch.html", rows)
    page = (tmp_path / "batch.html").read_text()
    assert '<a href="a/report.html">a/report.html</a>' in page
    assert 'href="b/person-0/report.html"' in page and 'href="b/person-1/report.html"' in page
    assert "n1<br>n2" in page


def test_same_files_as_refine(first_batch, inputs, tmp_path):
    """The batch runs `refine`'s own code: the refined tables are byte for byte those of `physiopose refine`."""
    _, out = first_batch
    res = CliRunner().invoke(
        app, ["refine", str(inputs / "b" / "walk.csv"), "-o", str(tmp_path / "r"), "-q", "--no-report"]
    )
    assert res.exit_code == 0, res.output
    for name in ("angles.csv", "bones.csv", "landmarks.csv", "refined.trc"):
        assert (tmp_path / "r" / name).read_bytes() == (out / "walk@b" / name).read_bytes(), name


def test_rerun_skips_the_inputs_done(first_batch, inputs, cluster, tmp_path):
    _, first = first_batch
    out = tmp_path / "out"
    shutil.copytree(first, out)
    before = {p: p.stat().st_mtime_ns for p in out.glob("*/summary.json")}
    res = _invoke(str(inputs), "-o", str(out), "--scheduler", cluster.scheduler_address, "--no-report")
    assert res.exit_code == 1  # the broken input is tried again, and fails again
    assert (
        res.output.strip()
        .splitlines()[-1]
        .startswith("batch: 5 inputs: 0 done, 4 skipped (finished earlier), 1 failed;")
    )
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/summary.json")} == before  # nothing rewritten
    rows, old = _by_name(out), _by_name(first)
    for key, r in rows.items():
        if key.startswith("broken"):
            assert r["status"] == "failed"
            continue
        assert r["status"] == "skipped"
        assert r["frames"] == old[key]["frames"]
        assert r["bone_length_variance_after_mm2"] == old[key]["bone_length_variance_after_mm2"]


def test_overwrite_redoes_and_a_folder_that_is_no_run_fails(inputs, cluster, tmp_path):
    out = tmp_path / "out"
    (out / "walk").mkdir(parents=True)
    (out / "walk" / "notes.txt").write_text("mine\n", encoding="utf-8")
    opts = batch.BatchOptions(no_report=True)
    r1 = batch.run_batch([inputs / "b" / "walk.csv"], out, options=opts, scheduler=cluster.scheduler_address)
    assert r1.rows[0]["status"] == "failed" and "already holds files" in r1.rows[0]["error"]
    assert (out / "walk" / "notes.txt").exists()  # not touched
    opts = batch.BatchOptions(no_report=True, overwrite=True)
    r2 = batch.run_batch([inputs / "b" / "walk.csv"], out, options=opts, scheduler=cluster.scheduler_address)
    assert r2.rows[0]["status"] == "done" and not (out / "walk" / "notes.txt").exists()
    r3 = batch.run_batch([inputs / "b" / "walk.csv"], out, options=opts, scheduler=cluster.scheduler_address)
    assert r3.rows[0]["status"] == "done"  # --overwrite: done again, not skipped


def test_default_local_cluster(inputs, tmp_path):
    """No --scheduler: a LocalCluster of --workers processes is started and closed."""
    out = tmp_path / "out"
    res = _invoke(str(inputs / "c" / "walk.parquet"), "-o", str(out), "--workers", "1", "--no-report")
    assert res.exit_code == 0, res.output
    assert "1 done, 0 skipped (finished earlier), 0 failed" in res.output and "1 worker." in res.output
    assert runner.completed_run_summary(out / "walk") is not None
    again = _invoke(str(inputs / "c" / "walk.parquet"), "-o", str(out), "--workers", "1")
    assert again.exit_code == 0 and "0 done, 1 skipped" in again.output and "no work to do" in again.output


@pytest.mark.parametrize(
    ("address", "said"),
    [
        ("tcp://127.0.0.1:9", "Timed out trying to connect to tcp://127.0.0.1:9"),
        ("nonsense", "missing port number in address 'nonsense'"),
    ],
)
def test_bad_scheduler_address_is_one_clear_line(inputs, tmp_path, address, said):
    res = _invoke(str(inputs / "b" / "walk.csv"), "-o", str(tmp_path / "out"), "--scheduler", address, "--timeout", "1")
    assert res.exit_code == 1
    lines = res.output.strip().splitlines()
    assert len(lines) == 1, res.output
    assert lines[0].startswith(f"physiopose: error: cannot connect to the Dask scheduler at {address!r} (")
    assert said in lines[0]


def test_workers_without_this_version_are_refused():
    class Cluster:  # what Client.wait_for_workers / Client.run answer
        def wait_for_workers(self, n, timeout):
            pass

        def run(self, function, *args, on_error):
            return {"tcp://w1:1": function(*args), "tcp://w2:1": "0.0.1", "tcp://w3:1": PackageNotFoundError("x")}

    with pytest.raises(RuntimeError) as exc:
        batch.check_workers(Cluster(), "tcp://s:8786", 1.0)
    msg = str(exc.value)
    assert f"need physiopose {physiopose.__version__} installed" in msg
    assert "tcp://w2:1: physiopose 0.0.1; tcp://w3:1: physiopose not installed" in msg
    assert "w1" not in msg


def test_a_worker_of_another_version_fails_its_inputs(inputs, tmp_path):
    item = batch.BatchInput(str(inputs / "b" / "walk.csv"), "landmarks", "walk")
    row = batch.process_input(item, str(tmp_path / "walk"), batch.BatchOptions(), "0.0.0")
    assert row["status"] == "failed"
    assert row["error"] == (
        f"this worker runs physiopose {physiopose.__version__}, the batch was started with 0.0.0: install the same "
        "version on every worker"
    )
    assert not (tmp_path / "walk").exists()


# ---------------------------------------------------------------------------------------------------------------
# inputs: folders, patterns, names
# ---------------------------------------------------------------------------------------------------------------
def test_folder_expansion_skips_run_folders_hidden_files_and_out(inputs, tmp_path):
    root = tmp_path / "rec"
    shutil.copytree(inputs, root)
    (root / "b" / ".hidden.mp4").write_text("x", encoding="utf-8")
    (root / "b" / "notes.txt").write_text("x", encoding="utf-8")
    (root / "old-run").mkdir()
    for name in ("summary.json", "landmarks.csv", "overlay.mp4"):  # a physiopose run folder: outputs, not inputs
        (root / "old-run" / name).write_text("{}", encoding="utf-8")
    (root / "out" / "x").mkdir(parents=True)
    (root / "out" / "x" / "landmarks.csv").write_text("x", encoding="utf-8")
    found = batch.expand_inputs([root], skip=[root / "out"])
    assert [p.relative_to(root).as_posix() for p in found] == [
        "broken.mp4",
        "a/clip.mp4",
        "b/clip.mp4",
        "b/walk.csv",  # its walk.csv.meta.json is not an input
        "c/walk.parquet",
    ]


def test_glob_patterns_and_duplicates(inputs):
    found = batch.expand_inputs([f"{inputs}/**/*.csv", f"{inputs}/*/clip.mp4", str(inputs / "b" / "walk.csv")])
    assert [p.relative_to(inputs).as_posix() for p in found] == ["b/walk.csv", "a/clip.mp4", "b/clip.mp4"]


def test_bad_inputs_refused_before_any_work(inputs, tmp_path):
    with pytest.raises(ValueError, match=r"no video or landmark file matches this pattern"):
        batch.expand_inputs([f"{inputs}/*.avi"])
    with pytest.raises(FileNotFoundError, match=r"input not found: .*missing\.mp4"):
        batch.expand_inputs([inputs / "missing.mp4"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"no video or landmark file in this folder"):
        batch.expand_inputs([tmp_path / "empty"])
    res = _invoke(f"{inputs}/*.avi", "-o", str(tmp_path / "out"))
    assert res.exit_code == 1
    assert res.output.strip() == f"physiopose: error: {inputs}/*.avi: no video or landmark file matches this pattern"
    assert not (tmp_path / "out").exists()


def test_output_names_are_unique():
    names = batch.output_names(
        [
            Path("/d/s1/cam/clip.mp4"),
            Path("/d/s2/cam/clip.mp4"),
            Path("/d/s2/cam/clip.csv"),
            Path("/e/walk.mp4"),
            Path("/e/Walk.json"),
            Path("/f/squat.mov"),
        ]
    )
    assert names == ["clip@s1+cam", "clip@s2+cam_mp4", "clip@s2+cam_csv", "walk_mp4", "Walk_json", "squat"]
    assert batch.output_names([Path("/a/x/clip.mp4"), Path("/b/x/clip.mp4")]) == ["clip@a+x", "clip@b+x"]
    assert batch.output_names([Path("/a/clip.mp4"), Path("/b/clip.mp4")]) == ["clip@a", "clip@b"]


def test_only_a_finished_run_folder_counts_as_done(first_batch, tmp_path):
    """completed_run_summary: summary.json reads and every file it lists is there (a folder cut short is not)."""
    _, out = first_batch
    folder = tmp_path / "walk"
    shutil.copytree(out / "walk@b", folder)
    summary = runner.completed_run_summary(folder)
    assert summary is not None and summary["summary"]["frames"] == LANDMARK_FRAMES
    (folder / "bones.csv").unlink()
    assert runner.completed_run_summary(folder) is None
    (folder / "summary.json").write_text("{not json", encoding="utf-8")
    assert runner.completed_run_summary(folder) is None
    assert runner.completed_run_summary(tmp_path / "nothing") is None


def test_rotate_reaches_run_but_not_refine():
    options = batch.BatchOptions(rotate=90, no_overlay=True, no_report=True)
    video = options.run_options(batch.BatchInput("/x/clip.mp4", "video", "clip"), "/out/clip")
    table = options.run_options(batch.BatchInput("/x/walk.csv", "landmarks", "walk"), "/out/walk")
    assert isinstance(video, runner.RunOptions) and isinstance(table, runner.RunOptions)
    assert (video.video, video.landmarks, video.outdir) == (Path("/x/clip.mp4"), None, Path("/out/clip"))
    assert video.rotate == 90 and not video.overlay and not video.report  # the videos' command turns their frames
    assert (table.landmarks, table.video) == (Path("/x/walk.csv"), None)
    assert table.rotate == 0 and not table.report  # landmark files have no frames to turn


def test_all_people_gives_each_person_a_folder_as_run_does(inputs, cluster, tmp_path):
    """Before: batch had no --all-people (its per-person folders were not a row of the table)."""
    folder = tmp_path / "in"
    _clip(folder / "clip.mp4", ALL_PEOPLE_FRAMES)  # the multi-person landmarker sees nobody in the first 6 frames
    shutil.copy(inputs / "b" / "walk.csv", folder / "walk.csv")
    shutil.copy(inputs / "b" / "walk.csv.meta.json", folder / "walk.csv.meta.json")
    out = tmp_path / "out"
    res = _invoke(str(folder), "-o", str(out), "--scheduler", cluster.scheduler_address, "--all-people", "--no-report")
    assert res.exit_code == 0, res.output
    rows = {Path(r["input"]).name: r for r in csv.DictReader(open(out / "batch.csv", encoding="utf-8"))}
    assert {r["status"] for r in rows.values()} == {"done"}
    for name in ("clip", "walk"):
        top = json.loads((out / name / "summary.json").read_text(encoding="utf-8"))
        assert top["people"]["all_people"] is True
        folders = [p["folder"] for p in top["people"]["runs"]]
        assert folders and top["outputs"]["files"] == [f + "/" for f in folders] + ["summary.json"]
        for f in folders:
            assert runner.completed_run_summary(out / name / f) is not None  # each a full run folder
        assert runner.completed_run_summary(out / name) is not None  # the batch skips it when run again
    walk = rows["walk.csv"]
    assert walk["frames"] == str(LANDMARK_FRAMES) and walk["people"] == str(len(folders))
    same = tmp_path / "refined"
    ref = CliRunner().invoke(
        app, ["refine", str(folder / "walk.csv"), "-o", str(same), "--all-people", "--no-report", "-q"]
    )
    assert ref.exit_code == 0, ref.output
    person = folders[0]
    assert sorted(p.name for p in (out / "walk" / person).iterdir()) == sorted(
        p.name for p in (same / person).iterdir()
    )
    mine = (out / "walk" / person / "angles.csv").read_text(encoding="utf-8")
    assert mine == (same / person / "angles.csv").read_text(encoding="utf-8")


def test_all_people_with_one_persons_option_refused_before_any_work(inputs, tmp_path):
    res = _invoke(str(inputs), "-o", str(tmp_path / "out"), "--all-people", "--person", "largest")
    assert res.exit_code == 1
    assert "--all-people refines everyone separately; --person names one person" in res.output
    assert not (tmp_path / "out").exists()


def test_bad_rotation_refused_before_any_work(inputs, tmp_path):
    res = _invoke(str(inputs), "-o", str(tmp_path / "out"), "--rotate", "45")
    assert res.exit_code == 1
    assert "--rotate must be 0, 90, 180 or 270" in res.output
    assert not (tmp_path / "out").exists()
