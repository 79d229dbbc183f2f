"""The TotalCapture route (`physiopose evaluate --totalcapture`) on a tiny synthetic folder in the Blaze2Cap layout.

No file of TotalCapture is used: the fixture writes a synthetic motion (``physiopose.synthetic.synthetic_pose``) as
Vicon-style ground truth (inches, Y-up lab frame), a calibration JSON for three cameras around the person, and
BlazePose-style ``(T, 33, 10)`` landmark arrays made by projecting the motion with a known lag per camera-sequence.
Camera 3's calibration in the JSON is wrong (rotated by 15°), so both of its camera-sequences must be rejected.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import INITIAL_RATIOS
from physiopose.evaluation import totalcapture as tc
from physiopose.evaluation.core import METHODS
from physiopose.synthetic import synthetic_pose

FPS = 60.0
T_BLAZE = 240  # 4 s: two 2 s blocks per camera-sequence
T_GT = 250
TAKES = {"acting3": 0.0, "walking2": 1.3}  # take -> start time of its motion (s); acting3 is a tuning take
LAGS = {
    ("acting3", 1): 3,
    ("acting3", 2): 1,
    ("acting3", 3): 2,
    ("walking2", 1): 0,
    ("walking2", 2): 4,
    ("walking2", 3): 2,
}
GT_NAMES = [
    "Hips",
    "Spine",
    "Spine1",
    "Spine2",
    "Spine3",
    "Neck",
    "Head",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
    "RightUpLeg",
    "RightLeg",
    "RightFoot",
    "LeftUpLeg",
    "LeftLeg",
    "LeftFoot",
]
K = dict(fx=1250.0, fy=1252.0, cx=959.5, cy=539.5)


def _look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lab (Y up) → camera (x right, y down, z forward): ``p_cam = R p_lab + t``."""
    z = target - centre
    z /= np.linalg.norm(z)
    y = np.array([0.0, -1.0, 0.0]) - z * (-z[1])  # "down", orthogonal to z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    return R, -R @ centre


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _cameras() -> dict[int, tuple[np.ndarray, np.ndarray]]:
    target = np.array([0.0, 1.0, 0.0])
    out = {}
    for k, az in ((1, 0.0), (2, 50.0), (3, -60.0)):
        a = np.radians(az)
        centre = np.array([4.5 * np.sin(a), 1.3, -4.5 * np.cos(a)])
        out[k] = _look_at(centre, target)
    return out


def _motion(t: np.ndarray) -> np.ndarray:
    """(T, 33, 3) lab metres, Y up, the person facing camera 1 (−Z)."""
    body = synthetic_pose(t, dict(INITIAL_RATIOS), 1.75)  # x right, y down, z away from the viewer
    lab = np.stack([-body[..., 0], -body[..., 1], body[..., 2]], axis=-1)  # 180° about Z: y up, facing −Z
    return lab + np.array([0.1, 0.95, 0.05])


def _gt_table(lab: np.ndarray) -> np.ndarray:
    """(T, 21, 3) joints in GT_NAMES order from the 33 landmarks."""
    named = {n: lab[:, i] for i, n in tc.JOINT_MAP.items()}
    hip = 0.5 * (lab[:, 23] + lab[:, 24])
    sh = 0.5 * (lab[:, 11] + lab[:, 12])
    cols = []
    for n in GT_NAMES:
        if n in named:
            cols.append(named[n])
        elif n == "Hips":
            cols.append(hip)
        elif n.startswith("Spine"):
            cols.append(hip + (0.2 + 0.15 * len(n)) * (sh - hip) / 2)
        elif n == "Neck":
            cols.append(sh + 0.05 * (sh - hip))
        elif n == "Head":
            cols.append(lab[:, 0])
        else:  # Left/RightShoulder: the clavicles
            cols.append(0.5 * (sh + (lab[:, 11] if n.startswith("Left") else lab[:, 12])))
    return np.stack(cols, axis=1)


def write_totalcapture(root: Path) -> Path:
    """The fixture folder (see the module docstring); returns ``root``."""
    rng = np.random.default_rng(0)
    cams = _cameras()
    cam = Camera(K["fx"], K["fy"], K["cx"], K["cy"], 1920, 1080)
    entries = []
    for k, (R, t) in cams.items():
        # camera 3's calibration does not fit its landmarks: its orientation is off by 15° (about its centre)
        R_file, t_file = (_rot_y(15.0) @ R, _rot_y(15.0) @ t) if k == 3 else (R, t)
        entries.append(
            {
                "camera_id": k,
                "image_bounds": {"min_row": 0.0, "max_row": 1079.0, "min_col": 0.0, "max_col": 1919.0},
                "intrinsics": K,
                "distortion": 0.0,
                "rotation_matrix": R_file.tolist(),
                "translation_vector": t_file.tolist(),
            }
        )
    ds = root / "totalcapture_dataset"
    ds.mkdir(parents=True)
    (ds / "calibration_params.json").write_text(
        json.dumps({"num_cameras": 3, "distortion_order": 1, "cameras": entries})
    )
    for take, t0 in TAKES.items():
        gt = _gt_table(_motion(t0 + np.arange(T_GT) / FPS)) / tc.INCH_M
        gdir = ds / "positions" / "S1" / take
        gdir.mkdir(parents=True)
        with (gdir / "gt_skel_gbl_pos.txt").open("w") as fh:
            fh.write("\t".join(GT_NAMES) + "\t\n")
            for row in gt:
                fh.write("\t".join(" ".join(f"{v:.5f}" for v in j) for j in row) + "\t\n")
        bdir = root / "blazeposeall" / "S1" / take
        bdir.mkdir(parents=True)
        for k, (R, t) in cams.items():
            lag = LAGS[(take, k)]
            lab = _motion(t0 + (np.arange(T_BLAZE) - lag) / FPS)  # blaze[t] shows the pose of gt[t - lag]
            pc = lab @ R.T + t
            norm = np.empty((T_BLAZE, 33, 3))
            norm[..., :2] = cam.project(pc) + rng.normal(0, 0.4, (T_BLAZE, 33, 2)) / [1920, 1080]
            norm[..., 2] = (pc[..., 2] - pc[:, 23:24, 2]) / 1920 * K["fx"] * 0.001
            world = pc - 0.5 * (pc[:, 23:24] + pc[:, 24:25])
            world = world * 0.95 + rng.normal(0, 0.02, world.shape) * [1, 1, 3]
            a = np.zeros((T_BLAZE, 33, 10), dtype=np.float32)
            a[..., 0:3] = world
            a[..., 3] = a[..., 8] = 0.95
            a[..., 4] = a[..., 9] = 1.0
            a[..., 5:8] = norm
            a[T_BLAZE - 2 :] = 0.0  # the last two frames: no person
            np.save(bdir / f"blaze_S1_{take}_cam{k}.npy", a)
    # an empty placeholder (a file over the snapshot's size limit) is skipped
    (root / "blazeposeall" / "S1" / "walking2" / "blaze_S1_walking2_cam4.npy").write_bytes(b"")
    return root


@pytest.fixture(scope="module")
def tc_root(tmp_path_factory) -> Path:
    return write_totalcapture(tmp_path_factory.mktemp("tc"))


@pytest.fixture(scope="module")
def tc_eval(tc_root, tmp_path_factory):
    from physiopose.evaluation.procedures import evaluate_totalcapture

    out = tmp_path_factory.mktemp("tc_out")
    return evaluate_totalcapture(tc_root, out, report=False), out


# --- loader ---------------------------------------------------------------------------------------------------------
def test_loader_reads_the_layout(tc_root):
    found = tc.find_sequences(tc_root)
    assert [(s, q, c) for s, q, c, _, _ in found] == [("S1", q, c) for q in sorted(TAKES) for c in (1, 2, 3)]
    gt, names = tc.read_positions(tc_root / "totalcapture_dataset/positions/S1/acting3/gt_skel_gbl_pos.txt")
    assert names == GT_NAMES and gt.shape == (T_GT, 21, 3)
    assert gt[:, 0, 1].mean() == pytest.approx(0.95, abs=0.05)  # inches -> metres, hips ~0.95 m up
    n, w, v = tc.read_landmarks(tc_root / "blazeposeall/S1/acting3/blaze_S1_acting3_cam1.npy")
    assert n.shape == w.shape == (T_BLAZE, 33, 3) and v.shape == (T_BLAZE, 33)
    assert np.isnan(n[-2:]).all() and np.isfinite(n[:-2]).all()


def test_calibration_errors_are_clear(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"cameras": [{"camera_id": 1, "intrinsics": {"fx": 1.0}}]}))
    with pytest.raises(ValueError, match="camera entry 1"):
        tc.read_calibration(p)
    p.write_text("[]")
    with pytest.raises(ValueError, match="'cameras' list"):
        tc.read_calibration(p)


def test_lag_is_recovered_exactly(tc_eval):
    res = tc_eval[0].results
    for name in res["sequences"]:
        _, take, cam = name.split("/")
        v = res["views"][name]
        assert v["lag_frames"] == LAGS[(take, int(cam[3:]))], name
        assert v["reprojection_px"] < 2.0
        errs = {int(k): e for k, e in v["lag_errors_px"].items()}
        assert min(errs, key=errs.get) == v["lag_frames"]
    assert res["reference"]["lag_frames"] == {n: res["views"][n]["lag_frames"] for n in res["sequences"]}


def test_miscalibrated_camera_is_rejected_and_listed(tc_eval):
    res = tc_eval[0].results
    assert [d["name"] for d in res["rejected"]] == ["S1/acting3/cam3", "S1/walking2/cam3"]
    for d in res["rejected"]:
        assert d["median_reprojection_px"] > 40 and "40 px" in d["reason"]
        assert d["name"] not in res["views"]
    assert res["sequences"] == ["S1/acting3/cam1", "S1/acting3/cam2", "S1/walking2/cam1", "S1/walking2/cam2"]


def test_results_have_the_new_fields(tc_eval):
    ev, out = tc_eval
    res = json.loads((out / "results.json").read_text())
    assert res["dataset"] == "totalcapture"
    assert res["splits"] == {
        "S1/acting3/cam1": "tuning",
        "S1/acting3/cam2": "tuning",
        "S1/walking2/cam1": "held-out",
        "S1/walking2/cam2": "held-out",
    }
    assert set(res["summary"]) == {"all", "tuning", "held-out"}
    for n in res["sequences"]:
        v = res["views"][n]
        assert v["person"] == "S1" and v["fps"] == FPS and v["camera"]["fx"] == K["fx"]
        for m in METHODS:
            d = v["methods"][m]
            assert d["angle_error_p95_deg"] >= d["angle_error_deg"]["mean"] > 0
            assert 0 <= d["share_below_12deg"] <= 1
            assert set(d["spikes"]) == {*ev.scores[n][m].spikes, "total"}
    for g in ("all", "tuning", "held-out"):
        for m in METHODS:
            d = res["summary"][g][m]
            members = [n for n in res["sequences"] if g == "all" or res["splits"][n] == g]
            assert d["spikes"]["total"] == sum(res["views"][n]["methods"][m]["spikes"]["total"] for n in members)
            pooled = np.concatenate([ev.scores[n][m].angles[k] for n in members for k in ev.scores[n][m].angles])
            assert d["angle_error_p95_deg"] == pytest.approx(np.nanpercentile(pooled, 95))
    # the refinement (calibrated camera) beats BlazePose's world landmarks on this easy synthetic motion; in MPJPE
    # without the posture prior (it learnt BlazePose's landmark definitions, which the synthetic person's 2D lacks:
    # tests/engine/test_pipeline.py's docstring)
    s = res["summary"]["all"]
    assert s["refined_no_prior"]["mpjpe_3d_mm"]["mean"] < s["blazepose"]["mpjpe_3d_mm"]["mean"]
    assert s["refined_reset"]["bone_length_variance_mm2"]["mean"] < s["blazepose"]["bone_length_variance_mm2"]["mean"]


def test_statistics_run_on_two_second_blocks(tc_eval):
    st = tc_eval[0].results["statistics"]
    assert st["unit"] == "block" and st["block_s"] == 2.0
    assert "2 s blocks" in st["test"] and "block" in st["caveat"]
    # 238 frames with a person per camera-sequence (minus the lag at the start): two 120-frame blocks each
    for name in tc_eval[0].results["sequences"]:
        assert st["per_angle"]["groups"][name]["left_knee_flexion"]["n"] == 2
    assert st["per_angle"]["groups"]["all"]["left_knee_flexion"]["n"] == 8
    assert st["summary"]["groups"]["refined_reset vs blazepose"]["mpjpe_3d"]["n"] == 8


def test_frames_off_the_subject_are_found_by_their_distance_not_by_swaps(tc_root):
    """A frame whose landmarks lie two body sizes from the projected ground truth is off the subject; the same
    frame with left and right exchanged (a BlazePose swap) or missing is not."""
    from physiopose.engine.skeleton import swap_labels

    cal = tc.read_calibration(tc_root / "totalcapture_dataset/calibration_params.json")
    cs = tc.load_camera_sequence(
        tc_root / "blazeposeall/S1/walking2/blaze_S1_walking2_cam1.npy",
        tc_root / "totalcapture_dataset/positions/S1/walking2/gt_skel_gbl_pos.txt",
        cal[1], "S1", "walking2", 1,
    )  # fmt: skip
    assert not cs.off_subject.any()
    cam = cs.calibration.camera
    n = cs.normalized.copy()
    px = cam.project(cs.reference[10, tc.JOINTS]) * [cam.width, cam.height]
    size = np.hypot(*(px.max(axis=0) - px.min(axis=0)))
    n[10, :, 0] += 2.0 * size / cam.width  # two body sizes to the right
    n[20] = swap_labels(n[20], True, True)
    n[30] = np.nan
    off = tc.off_subject_frames(cs.reference, n, cam)
    assert np.flatnonzero(off).tolist() == [10]
    assert not tc.off_subject_frames(cs.reference, n, cam, max_ratio=2.5)[10]  # the bound is the size ratio


def test_frames_off_the_subject_are_counted_and_not_scored(tc_root, tmp_path):
    """50 frames of one camera-sequence moved off the subject: listed with their count, left out of every method's
    scores (50 frames fewer than with ``score_off_subject``), the rest scored as before."""
    import shutil

    from physiopose.evaluation.procedures import evaluate_totalcapture

    root = tmp_path / "tc"
    shutil.copytree(tc_root, root)
    f = root / "blazeposeall/S1/walking2/blaze_S1_walking2_cam1.npy"
    a = np.load(f)
    a[100:150, :, 5] += 1.5  # 2880 px to the right: another object's landmarks
    np.save(f, a)
    kw = dict(sequences=["walking2"], cameras=[1], report=False)
    gated = evaluate_totalcapture(root, tmp_path / "gated", **{**kw, "report": True}).results
    report = (tmp_path / "gated" / "report.md").read_text()
    assert "### Frames off the subject (not scored)" in report and "| S1/walking2/cam1 | 50 |" in report
    every = evaluate_totalcapture(root, tmp_path / "every", score_off_subject=True, **kw).results
    name = "S1/walking2/cam1"
    assert gated["excluded_frames"] == [
        {"name": name, "frames": 50, "scored": False, "reason": gated["excluded_frames"][0]["reason"]}
    ]
    assert "not on the subject" in gated["excluded_frames"][0]["reason"]
    assert gated["views"][name]["off_subject_frames"] == 50 and every["excluded_frames"][0]["scored"] is True
    for m in ("blazepose", "refined_reset"):
        assert every["summary"]["all"][m]["n_frames"] - gated["summary"]["all"][m]["n_frames"] == 50
    # the frames left out were BlazePose's worst by far
    assert (
        gated["summary"]["all"]["blazepose"]["mpjpe_xy_mm"]["mean"]
        < every["summary"]["all"]["blazepose"]["mpjpe_xy_mm"]["mean"]
    )


def test_no_intrinsics_refines_without_a_camera(tc_root, tmp_path):
    from physiopose.evaluation.procedures import evaluate_totalcapture

    ev = evaluate_totalcapture(tc_root, tmp_path, sequences=["walking2"], cameras=[1], intrinsics=False, report=False)
    v = ev.results["views"]["S1/walking2/cam1"]
    assert v["camera"] is None and v["intrinsics"].startswith("none")
    assert v["lag_frames"] == LAGS[("walking2", 1)] and ev.results["rejected"] == []


def test_compact_report_for_many_sequences(tc_eval, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from physiopose.evaluation import report

    monkeypatch.setattr(report, "COMPACT_ABOVE", 2)
    text = report.write_report(tc_eval[0], tmp_path).read_text()
    for heading in (
        "## Summary",
        "## Sequences",
        "### Rejected",
        "## MPJPE",
        "## Body-angle errors",
        "## Statistical significance",
        "## Ablation",
    ):
        assert heading in text
    assert "S1/walking2/cam3" in text and "p95" in text and "spikes" in text and "2 s block" in text
    assert "| S1/acting3/cam1 | tuning |" in text  # one row per sequence
    assert "<details>" not in text  # no per-sequence tables in compact mode
    assert (tmp_path / "fig_per_sequence.png").stat().st_size > 10_000
    assert not (tmp_path / "fig_mpjpe_time.png").exists()


# --- command line ---------------------------------------------------------------------------------------------------
def _invoke(args: list[str]):
    typer_testing = pytest.importorskip("typer.testing")
    from physiopose.cli import app

    return typer_testing.CliRunner().invoke(app, ["evaluate", *args])


def test_cli_totalcapture_writes_report(tc_root, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "out"
    r = _invoke(
        [
            "--totalcapture",
            str(tc_root),
            "--subjects",
            "S1",
            "--sequences",
            "walking2",
            "--cameras",
            "1,3",
            "-o",
            str(out),
        ]
    )
    assert r.exit_code == 0, r.output
    assert "held-out (" in r.output or "all (" in r.output
    assert "S1/walking2/cam3" in r.output and "rejected" in r.output
    text = (out / "report.md").read_text()
    assert "### Rejected" in text and "S1/walking2/cam3" in text
    res = json.loads((out / "results.json").read_text())
    assert res["sequences"] == ["S1/walking2/cam1"] and res["rejected"][0]["name"] == "S1/walking2/cam3"


@pytest.mark.parametrize(
    "args, code, message",
    [
        (["--totalcapture", "{empty}"], 1, "blazeposeall/ and totalcapture_dataset/"),
        (["--totalcapture", "{missing}"], 1, "TotalCapture folder not found"),
        (["--totalcapture", "{root}", "--subjects", "S9"], 1, "subject 'S9' not found"),
        (["--totalcapture", "{root}", "--sequences", "rom9"], 1, "rom9 not found"),
        (["--totalcapture", "{root}", "--cameras", "7"], 1, "camera(s) 7 not found"),
        (["--totalcapture", "{root}", "--cameras", "x"], 2, "--cameras must be"),
        (
            ["--totalcapture", "{root}", "--cameras", "3", "--sequences", "acting3"],
            1,
            "every camera-sequence was rejected",
        ),
        (["--totalcapture", "{root}", "--multiview", "{root}"], 2, "exactly one of"),
        (["--multiview", "{root}", "--sequences", "acting3"], 2, "go with --totalcapture"),
    ],
)
def test_cli_bad_folders_and_options_give_a_clear_error(tc_root, tmp_path, args, code, message):
    (tmp_path / "empty").mkdir()
    subst = {"{root}": str(tc_root), "{empty}": str(tmp_path / "empty"), "{missing}": str(tmp_path / "nope")}
    r = _invoke([subst.get(a, a) for a in args] + ["-o", str(tmp_path / "o")])
    assert r.exit_code == code, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("physiopose: error:"), r.output
    assert message in lines[0]


def test_calibration_file_missing_is_a_clear_error(tc_root, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(tc_root, root)
    (root / "totalcapture_dataset" / "calibration_params.json").unlink()
    r = _invoke(["--totalcapture", str(root), "-o", str(tmp_path / "o")])
    assert r.exit_code == 1 and "calibration file not found" in r.output
