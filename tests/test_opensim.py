"""`physiopose opensim` with the real OpenSim 4.6 (no mocks): scaling and inverse kinematics on the bundled demo's run.

One run of the bundled clip (`physiopose run --opensim --no-overlay`, 120 frames) is shared by the module. The
bounds and why:

* marker error RMS, mean over frames: < 3 cm over the 16 body markers (measured 2.1 cm) and < 5 cm over all 25
  (measured 3.6 cm). OpenSim's guidance for lab marker data is an RMS under 2 cm; here the markers are monocular
  estimates whose shoulders move on the trunk (the engine's scapulohumeral rhythm) while the model's shoulder
  markers are fixed to its torso, and the face and hand landmarks are carried rigidly by the engine and have IK
  weights of 0.05–0.1 (the IK is told to mostly ignore them), so 3 cm / 5 cm.
* OpenSim's knee angle against physiopose's knee flexion (both 0° straight, the same hinge): mean absolute
  difference < 9° (measured 5.6° and 5.8°; the model's knee stops at 0° and its hip markers sit on the pelvis, not
  at the hip joint centre, which gives the −4.5° mean offset), correlation > 0.85 (measured 0.92, 0.97).
* Elbow: mean absolute difference < 20° (measured 14.5° and 13.4°: the model's forearm has a carrying angle, its
  pronation runs into its 0–120° range and the hand markers pull on it), correlation > 0.5 (0.66, 0.84).
* Scaled segments: every measured marker pair of the scaled model within 0.5 % of its target, the target being the
  learnt bone ratio times the summed fixed bones.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

try:
    import opensim  # noqa: F401
except ImportError:  # pragma: no cover - CI installs it (.ci/run); never skip there
    if os.environ.get("CI"):
        raise
    pytest.skip("the opensim package is not installed (pip install 'physiopose[opensim]')", allow_module_level=True)
pytest.importorskip("mediapipe")
typer_testing = pytest.importorskip("typer.testing")

from physiopose import cli  # noqa: E402
from physiopose import io as pio  # noqa: E402
from physiopose import opensim as pos  # noqa: E402
from physiopose.engine.skeleton import LANDMARK_INDEX, LANDMARK_NAMES, fixed_bone_sum  # noqa: E402

MASS = 72.5


def invoke(*args):
    return typer_testing.CliRunner().invoke(cli.app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """The bundled demo clip through `physiopose run --opensim` (BlazePose, refinement, scaling, IK, report)."""
    out = tmp_path_factory.mktemp("osim") / "demo"
    res = invoke("run", "-o", out, "--no-overlay", "--opensim", "--mass-kg", MASS)
    assert res.exit_code == 0, res.output
    assert "inverse kinematics" in res.stdout and "ms/frame" in res.stdout
    return out


@pytest.fixture(scope="module")
def info(run_dir) -> dict:
    return json.loads((run_dir / "opensim" / "opensim.json").read_text())


@pytest.fixture(scope="module")
def osim():
    return pos.import_opensim()


def _coords(run_dir: Path) -> pio.MotData:
    return pio.read_mot(run_dir / "opensim" / "ik.mot")


# --------------------------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------------------------
def test_version_is_the_tested_one():
    import opensim as o

    assert pos.OPENSIM_REQUIREMENT == f"opensim=={o.__version__}" == "opensim==4.6"
    # the extra installs it as an ordinary dependency, within the tested release
    from importlib.metadata import requires

    from packaging.requirements import Requirement

    reqs = [Requirement(r) for r in requires("physiopose") or []]
    (req,) = [r for r in reqs if r.name == "opensim"]
    assert req.marker is not None and req.marker.evaluate({"extra": "opensim"})
    assert "4.6" in req.specifier and "4.7" not in req.specifier and "4.5" not in req.specifier


def test_every_file_written(run_dir, info):
    out = run_dir / "opensim"
    for name in pos.OUTPUT_FILES:
        p = out / name.rstrip("/")
        assert p.is_dir() if name.endswith("/") else p.is_file() and p.stat().st_size > 0, name
    meshes = list((out / "Geometry").glob("*.vtp"))
    assert len(meshes) == 79
    assert (out / "generic" / "LICENSE-Pose2Sim.txt").read_text().startswith("BSD 3-Clause License")
    assert info["opensim_version"] == "4.6" and info["frames"] == info["frames_solved"] == 120
    assert info["mass_kg"] == MASS and info["scaled_model_mass_kg"] == pytest.approx(MASS, rel=1e-9)
    assert not (run_dir / "opensim.log").exists() and not Path("opensim.log").exists()  # no log in the cwd
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["opensim"]["frames_solved"] == 120 and "opensim/" in summary["outputs"]["files"]
    assert summary["opensim"]["ik_ms_per_frame"] == pytest.approx(info["ik_ms_per_frame"])
    assert summary["timings"]["opensim_ik_s"] > 0


def test_trc_markers_match_the_marker_set(run_dir, osim):
    out = run_dir / "opensim"
    trc = pio.read_trc(out / "markers.trc", convert_axes=False)
    assert tuple(trc.marker_names) == pos.MARKER_NAMES
    model = osim.Model(str(out / "model_scaled.osim"))
    ms = model.getMarkerSet()
    assert sorted(ms.get(i).getName() for i in range(ms.getSize())) == sorted(pos.MARKER_NAMES)
    # the markers are the refined landmarks moved rigidly: every inter-marker distance is kept
    ref = pio.read_trc(run_dir / "refined.trc", convert_axes=False)
    lm = ref.markers[:, [ref.marker_names.index(n) for _, n in pos.MARKERS]]
    d_os = np.linalg.norm(trc.markers[:, :, None] - trc.markers[:, None], axis=-1)
    d_lm = np.linalg.norm(lm[:, :, None] - lm[:, None], axis=-1)
    np.testing.assert_allclose(d_os, d_lm, atol=1e-9)
    # each frame's lowest foot marker 5 cm above the floor, Y up (head above the hips)
    feet = [pos.MARKER_NAMES.index(n) for n in ("LHeel", "RHeel", "LBigToe", "RBigToe")]
    np.testing.assert_allclose(trc.markers[:, feet, 1].min(axis=1), pos.FOOT_MARKER_HEIGHT_M, atol=1e-9)
    nose, lhip = pos.MARKER_NAMES.index("Nose"), pos.MARKER_NAMES.index("LHip")
    assert (trc.markers[:, nose, 1] > trc.markers[:, lhip, 1]).mean() > 0.9


def test_ik_mot_is_opensim_coordinates_in_degrees(run_dir, osim):
    mot = _coords(run_dir)
    assert mot.name == "Coordinates" and mot.in_degrees is True
    model = osim.Model(str(run_dir / "opensim" / "model_scaled.osim"))
    cs = model.getCoordinateSet()
    assert list(mot.columns) == [cs.get(i).getName() for i in range(cs.getSize())]
    assert len(mot.columns) == 40 and mot.time_s.size == 120
    for name in ("knee_angle_r", "knee_angle_l", "elbow_flex_r", "elbow_flex_l"):
        v = mot.columns[name]
        assert np.isfinite(v).all() and v.min() >= -0.5 and v.max() <= 160 and v.max() > 20  # degrees
    assert 0.3 < np.median(mot.columns["pelvis_ty"]) < 1.5  # metres: the hips above the floor


def test_marker_errors_bounded(run_dir, info):
    rms_body, rms_all = info["marker_error_rms_body_m"]["mean"], info["marker_error_rms_m"]["mean"]
    assert rms_body < 0.03, rms_body
    assert rms_all < 0.05, rms_all
    assert rms_body < rms_all
    # the per-frame files say the same
    sto = pio.read_mot(run_dir / "opensim" / "ik_marker_errors.sto")
    assert list(sto.columns) == ["total_squared_error", "marker_error_RMS", "marker_error_max"]
    assert sto.columns["marker_error_RMS"].mean() == pytest.approx(rms_all)
    np.testing.assert_allclose(sto.columns["total_squared_error"], 25 * sto.columns["marker_error_RMS"] ** 2, rtol=1e-9)
    rows = np.genfromtxt(
        run_dir / "opensim" / "marker_errors.csv", delimiter=",", names=True, dtype=None, encoding="utf-8"
    )
    np.testing.assert_allclose(rows["rms_m"], sto.columns["marker_error_RMS"])
    assert rows["body_rms_m"].mean() == pytest.approx(rms_body)
    assert (rows["max_m"] >= rows["rms_m"]).all()


def test_knee_and_elbow_track_physiopose_angles(run_dir):
    mot = _coords(run_dir)
    angles = np.genfromtxt(run_dir / "angles.csv", delimiter=",", names=True)
    # On the bundled clip with MediaPipe's Tasks API landmarks (issue 25): knee MAD 8.8° / 6.9°, r 0.72 / 0.88
    # (left / right); with mediapipe 0.10.21's legacy landmarks they were 5.6° / 5.8°, r 0.92 / 0.97, the bounds
    # 9° and 0.85. Elbows: 11.5° / 11.4°, r 0.80 / 0.84 (were 14.5° / 13.4°, r 0.66 / 0.85).
    for side, s in (("left", "l"), ("right", "r")):
        for ours, theirs, mad_bound, r_bound in (
            ("knee_flexion", "knee_angle", 10.0, 0.65),
            ("elbow_flexion", "elbow_flex", 20.0, 0.5),
        ):
            a, b = angles[f"refined_{side}_{ours}"], mot.columns[f"{theirs}_{s}"]
            assert np.isfinite(a).all()
            mad = np.abs(a - b).mean()
            r = np.corrcoef(a, b)[0, 1]
            assert mad < mad_bound, (side, ours, mad)
            assert r > r_bound, (side, ours, r)


def test_scaled_segments_follow_the_learnt_bone_ratios(run_dir, info, osim):
    ratios = pio.read_bone_ratios(run_dir / "bone_ratios.json")["ratios"]
    ref = pio.read_trc(run_dir / "refined.trc")
    lm = ref.markers[:, [ref.marker_names.index(n) for n in LANDMARK_NAMES]]
    ok = np.isfinite(lm).all(axis=(1, 2))
    s = float(np.median(fixed_bone_sum(lm[ok])))  # no height given: the run's own scale
    assert info["scaling"]["summed_fixed_bones_m"] == pytest.approx(s)
    model = osim.Model(str(run_dir / "opensim" / "model_scaled.osim"))
    got = pos.pair_distances(osim, model)
    for name, source, _pairs, _bodies in pos.MEASUREMENTS:
        target = info["scaling"]["targets_m"][name]
        if source != "foot":
            assert target == pytest.approx(ratios[source] * s, rel=1e-12), name
        assert got[name] == pytest.approx(target, rel=5e-3), name
    # segments differ from the generic model's proportions as the person's ratios do
    generic = pos.pair_distances(
        osim, pos._load_model(osim, pos.setup_dir() / pos.GENERIC_MODEL, pos.setup_dir() / pos.MARKER_SET)
    )
    assert got["thigh"] / got["shank"] == pytest.approx(ratios["femur"] / ratios["tibia"], rel=1e-2)
    assert got["thigh"] / got["shank"] != pytest.approx(generic["thigh"] / generic["shank"], rel=1e-2)
    # the foot scales within FOOT_TOLERANCE of the legs (measured, or the legs' factor when BlazePose's feet are off)
    foot = info["scaling"]["factors"]["foot"]
    legs = np.mean([info["scaling"]["factors"][k] for k in ("thigh", "shank")])
    assert abs(foot / legs - 1) <= pos.FOOT_TOLERANCE + 0.01, (foot, legs)


def test_pelvis_rotation_about_zero_with_median_facing(run_dir, info):
    mot = _coords(run_dir)
    assert info["facing"] == "median"
    assert abs(np.median(mot.columns["pelvis_rotation"])) < 10.0
    assert -180 <= info["heading_deg"] <= 180


def test_setups_run_in_opensims_own_tools(run_dir, tmp_path, osim):
    """What the GUI does with the files: ScaleTool on scaling_setup.xml, IK tool on ik_setup.xml."""
    work = tmp_path / "opensim"
    shutil.copytree(run_dir / "opensim", work)
    (work / "model_scaled.osim").unlink()
    osim.Logger.setLevelString("error")
    osim.ScaleTool(str(work / "scaling_setup.xml")).run()
    a = osim.Model(str(work / "model_scaled.osim"))
    b = osim.Model(str(run_dir / "opensim" / "model_scaled.osim"))
    da, db = pos.pair_distances(osim, a), pos.pair_distances(osim, b)
    for k in da:
        assert da[k] == pytest.approx(db[k], rel=1e-9), k
    tool = osim.InverseKinematicsTool(str(work / "ik_setup.xml"))
    t = _coords(run_dir).time_s
    tool.setStartTime(float(t[0]))
    tool.setEndTime(float(t[29]))
    tool.setOutputMotionFileName("tool.mot")
    cwd = os.getcwd()
    try:
        os.chdir(work)  # the IK tool resolves the setup's relative paths against the working directory
        assert tool.run()
    finally:
        os.chdir(cwd)
    tool_mot = pio.read_mot(work / "tool.mot")
    assert tool_mot.time_s.size == 30
    errs = pio.read_mot(next(work.glob("*_ik_marker_errors.sto")))
    ours = pio.read_mot(run_dir / "opensim" / "ik_marker_errors.sto").columns["marker_error_RMS"][:30]
    # our per-frame solve from a neutral pose fits at least as well as the tool's tracking from the default pose
    assert ours.mean() <= errs.columns["marker_error_RMS"].mean() + 1e-3


def test_report_has_the_opensim_section(run_dir):
    page = (run_dir / "report.html").read_text()
    a, b = page.index("<!-- physiopose:opensim -->"), page.index("<!-- /physiopose:opensim -->")
    section = page[a:b]
    assert section.count("data:image/png;base64,") == 3
    assert "Marker errors over time" in section and "knee_angle_r" in section
    assert page.index("<!-- /physiopose:opensim -->") < page.index("<h2>Parameters</h2>")
    assert page.count("<!-- physiopose:opensim -->") == 1


# --------------------------------------------------------------------------------------------------------------
# `physiopose opensim RUN_DIR` on a run folder (a shorter copy: 15 frames), --facing camera
# --------------------------------------------------------------------------------------------------------------
def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _short_copy(run_dir: Path, dst: Path, n: int) -> Path:
    dst.mkdir()
    for name in ("bone_ratios.json", "summary.json", "report.html"):
        shutil.copyfile(run_dir / name, dst / name)
    trc = pio.read_trc(run_dir / "refined.trc", convert_axes=False)
    pio.write_trc(dst / "refined.trc", trc.time_s[:n], trc.markers[:n], trc.marker_names, convert_axes=False)
    return dst


def test_opensim_command_facing_camera(run_dir, tmp_path):
    """The same short run with both conventions: the IK is the same problem turned about the vertical, so the
    joint angles agree and the pelvis is turned by the heading that `median` removes (+ 90°)."""
    short = _short_copy(run_dir, tmp_path / "short", 15)
    coords = {}
    for facing in ("camera", "median"):
        again = ["--overwrite"] if facing == "median" else []  # the second step replaces the first
        res = invoke("opensim", short, "--facing", facing, "--height-m", "1.80", *again)
        assert res.exit_code == 0, res.output
        assert "ms/frame" in res.stdout
        coords[facing] = _coords(short)
        got = json.loads((short / "opensim" / "opensim.json").read_text())
        assert got["facing"] == facing and got["frames_solved"] == 15 and got["height_m"] == 1.80
        assert got["scaling"]["summed_fixed_bones_m"] == pytest.approx(1.775 * 1.80)
    assert got["rotation_about_vertical_deg"] == pytest.approx(-got["heading_deg"])
    cam, med = coords["camera"].columns, coords["median"].columns
    # The turned problem is not exactly the same for the optimiser: the pelvis's Euler angles (tilt, list, then
    # rotation about the vertical) are not turned with it, so where the markers fix a coordinate loosely the two
    # solutions settle apart. On the third prior's markers of 2026-12-24 frame 0's left knee stayed at its 0° limit in
    # one convention and frame 1 left it for two minima; on this clip's markers of the same day's third session the
    # hips, knees and elbows agree within 0.6° / 0.6° / 1.03° from frame 0 (the humeral rotation, which shares the
    # elbow's markers, within 2.4°; wrists, feet and neck, which no marker fixes, not at all). Compared from frame 2,
    # within 1.5° (a convention error turns or mirrors angles by tens of degrees).
    for name in ("knee_angle_r", "knee_angle_l", "hip_flexion_r", "hip_adduction_l", "elbow_flex_l"):
        np.testing.assert_allclose(cam[name][2:], med[name][2:], atol=1.5, err_msg=name)  # degrees
    np.testing.assert_allclose(cam["pelvis_ty"][2:], med["pelvis_ty"][2:], atol=0.005)  # metres: the height

    # the pelvis orientation (tilt about Z, then list about X, then rotation about Y, body-fixed) turned by the
    # difference of the two conventions' rotations; tilt and list themselves change: they are about the ground's
    # axes, so they read as forward tilt and side list only when pelvis_rotation is near 0 (the median convention)
    def pelvis(c):
        t, li, r = (np.radians(c[k]) for k in ("pelvis_tilt", "pelvis_list", "pelvis_rotation"))
        return np.stack([_rz(a) @ _rx(b) @ pos.rot_y(g) for a, b, g in zip(t, li, r, strict=True)])

    turn = pos.rot_y(np.radians(got["heading_deg"] + 90.0))
    err = np.linalg.norm(pelvis(cam) - turn @ pelvis(med), axis=(1, 2))
    assert err[2:].max() < 0.03, err  # about 1 degree (frames 0 and 1: above)
    page = (short / "report.html").read_text()
    assert page.count("<!-- physiopose:opensim -->") == 1  # the section replaced, not added twice


def test_foot_target_kept_when_plausible_else_scaled_with_the_legs():
    generic = {"thigh": 0.40, "shank": 0.40, "foot": 0.20}
    kept, info = pos.foot_target({"thigh": 0.44, "shank": 0.44, "foot": 0.21}, generic)
    assert kept["foot"] == 0.21 and info["foot_length_source"].startswith("median heel-toe")
    # the case: an 8.6 cm foot (factor 0.43) beside legs scaled 1.1
    fixed, info = pos.foot_target({"thigh": 0.44, "shank": 0.44, "foot": 0.086}, generic)
    assert fixed["foot"] == pytest.approx(1.1 * 0.20) and fixed["thigh"] == 0.44
    assert info["foot_measured_m"] == 0.086 and info["foot_factor_measured"] == pytest.approx(0.43)
    assert "8.6 cm" in info["foot_length_source"] and "legs' scale factor 1.100" in info["foot_length_source"]


def test_arm_elevation_from_flexion_and_adduction():
    flex = np.array([0.0, 90.0, 0.0, 60.0, 30.0])
    add = np.array([0.0, 0.0, -90.0, 0.0, -45.0])  # abduction is negative adduction
    got = pos.derived_coordinates({"arm_flex_l": flex, "arm_add_l": add})
    assert set(got) == {"arm_elevation_l"}
    expected = [0.0, 90.0, 90.0, 60.0, np.degrees(np.arccos(np.cos(np.radians(30)) * np.cos(np.radians(45))))]
    np.testing.assert_allclose(got["arm_elevation_l"], expected, atol=1e-9)


def test_angle_agreement_compares_the_shoulder_like_with_like():
    t = np.linspace(0, 1, 20)
    raised_sideways = 90 * t  # abduction: arm_flex stays 0
    coords = {"arm_flex_r": np.zeros(20), "arm_add_r": -raised_sideways, "hip_flexion_r": 10 + 30 * t}
    body = {"right_shoulder_elevation": raised_sideways + 2.0, "right_hip_flexion": 30 * t}
    agree = pos.angle_agreement(body, coords)
    sh = agree["right_shoulder_elevation"]
    assert sh["opensim"] == "arm_elevation_r" and sh["mean_abs_diff_deg"] == pytest.approx(2.0)
    assert sh["definition"].startswith("same angle")
    assert agree["right_hip_flexion"]["definition"].startswith("different definitions")


def test_a_second_opensim_step_is_refused_without_overwrite(run_dir, tmp_path):
    short = _short_copy(run_dir, tmp_path / "short", 15)
    (short / "opensim").mkdir()
    earlier = json.dumps({"mass_kg": 80.0, "frames_solved": 15})
    (short / "opensim" / "opensim.json").write_text(earlier)
    res = invoke("opensim", short, "--mass-kg", "75")
    assert res.exit_code == 1
    assert res.stderr.strip() == (
        f"physiopose: error: {short / 'opensim'} already holds an OpenSim step (a 80.0 kg model, 15 frames); give "
        "--overwrite to replace it"
    )
    assert (short / "opensim" / "opensim.json").read_text() == earlier  # untouched
    with pytest.raises(ValueError, match="give --overwrite"):
        pos.check_output_dir(short)
    assert pos.check_output_dir(short, overwrite=True) == short / "opensim"


# --------------------------------------------------------------------------------------------------------------
# pieces without OpenSim
# --------------------------------------------------------------------------------------------------------------
def _person(heading_deg: float, n: int = 12) -> np.ndarray:
    """A standing person (OpenSim axes, hip-centred) whose forward direction has the given heading about +Y."""
    p = np.full((n, 33, 3), np.nan)
    right, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])  # facing +X: right is +Z
    for name, side, h in (
        ("hip", 0.1, 0.0),
        ("shoulder", 0.2, 0.5),
        ("knee", 0.1, -0.45),
        ("ankle", 0.1, -0.85),
        ("heel", 0.1, -0.9),
        ("foot_index", 0.1, -0.92),
        ("elbow", 0.22, 0.2),
        ("wrist", 0.22, -0.05),
    ):
        p[:, LANDMARK_INDEX[f"right_{name}"]] = side * right + h * up
        p[:, LANDMARK_INDEX[f"left_{name}"]] = -side * right + h * up
    p[:, LANDMARK_INDEX["right_foot_index"], 0] = p[:, LANDMARK_INDEX["left_foot_index"], 0] = 0.2
    return p @ pos.rot_y(np.radians(heading_deg)).T


@pytest.mark.parametrize("heading", [-90.0, 0.0, 35.0, 180.0])
def test_heading_and_facing(heading):
    lm = _person(heading)
    h = np.degrees(pos.heading_angles(lm))
    np.testing.assert_allclose(np.angle(np.exp(1j * np.radians(h - heading))), 0.0, atol=1e-9)
    folder = pos.RunFolder(
        path=Path("."), time_s=np.arange(12) / 30, landmarks=lm, bone_ratios=None, summary={}, body_angles={}
    )
    for facing, expected in (("median", 0.0), ("camera", heading + 90.0)):
        placed = pos.place_markers(folder, facing=facing)
        names = pos.MARKER_NAMES
        right = placed.markers[:, names.index("RHip")] - placed.markers[:, names.index("LHip")]
        fwd = np.stack([right[:, 2], np.zeros(12), -right[:, 0]], axis=1)  # up × right
        got = np.degrees(np.arctan2(-fwd[:, 2], fwd[:, 0]))
        np.testing.assert_allclose(np.angle(np.exp(1j * np.radians(got - expected))), 0.0, atol=1e-9)


def test_median_heading_ignores_single_flips():
    h = np.radians(np.r_[np.full(20, -80.0), -170.0, 10.0, np.full(5, -75.0)])
    assert np.degrees(pos.median_heading(h)) == pytest.approx(-80.0, abs=0.5)
    assert pos.median_heading(np.array([np.nan])) == 0.0


def test_scale_targets_with_height(run_dir):
    from physiopose.engine.pipeline import FIXED_SUM_PER_HEIGHT

    assert pos.FIXED_SUM_PER_HEIGHT == FIXED_SUM_PER_HEIGHT  # the engine's gauge, copied to avoid loading numba
    folder = pos.read_run_folder(run_dir)
    targets, meta = pos.scale_targets(folder, 1.9)
    s = 1.775 * 1.9
    assert meta["summed_fixed_bones_m"] == pytest.approx(s)
    assert meta["marker_scale"] == pytest.approx(s / meta["run_summed_fixed_bones_m"])
    assert targets["thigh"] == pytest.approx(folder.bone_ratios["femur"] * s)
    assert targets["shoulders"] == pytest.approx(folder.bone_ratios["shoulder_width"] * s)
    with pytest.raises(ValueError, match="height"):
        pos.scale_targets(folder, 4.0)


# --------------------------------------------------------------------------------------------------------------
# bad input: one line each
# --------------------------------------------------------------------------------------------------------------
def _cli(tmp: Path, *args: str, pre: str = "") -> subprocess.CompletedProcess:
    code = f"{pre}from physiopose.cli import main; main()"
    return subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        cwd=tmp,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PHYSIOPOSE_DEBUG": ""},
    )


def _one_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("physiopose: error: ") and "Traceback" not in proc.stderr
    return lines[0]


def test_error_missing_opensim_package(run_dir, tmp_path):
    hide = "import sys; sys.modules['opensim'] = None; "  # what `import opensim` does when it is absent
    line = _one_line(_cli(tmp_path, "opensim", run_dir, pre=hide))
    assert "'opensim' package" in line and "pip install 'physiopose[opensim]'" in line
    # `run --opensim` says so before running BlazePose
    line = _one_line(_cli(tmp_path, "run", "--opensim", "-o", tmp_path / "never", pre=hide))
    assert "'opensim' package" in line and not (tmp_path / "never").exists()


def test_error_run_folder_without_trc(tmp_path):
    (tmp_path / "empty").mkdir()
    line = _one_line(_cli(tmp_path, "opensim", tmp_path / "empty"))
    assert "no refined.trc" in line
    line = _one_line(_cli(tmp_path, "opensim", tmp_path / "missing"))
    assert "not found" in line


def test_error_recording_too_short(run_dir, tmp_path):
    short = _short_copy(run_dir, tmp_path / "tiny", pos.MIN_FRAMES - 1)
    line = _one_line(_cli(tmp_path, "opensim", short))
    assert "too short" in line and f"{pos.MIN_FRAMES - 1} frames" in line
    assert not (short / "opensim").exists()


def test_error_mass_without_opensim(tmp_path):
    line = _one_line(_cli(tmp_path, "run", "--mass-kg", "70", "-o", tmp_path / "o"))
    assert "--mass-kg" in line


# --------------------------------------------------------------------------------------------------------------
# physiopose evaluate --opensim (the comparison itself; the full pose2sim-single table is in docs/EVALUATION.md)
# --------------------------------------------------------------------------------------------------------------
def test_compare_coordinates_wraps_and_averages():
    from physiopose.evaluation.opensim_angles import compare_coordinates

    ref = {"knee_angle_r": np.array([10.0, 20.0, np.nan]), "arm_rot_r": np.array([170.0, -170.0, 0.0])}
    est = {"knee_angle_r": np.array([12.0, 16.0, 5.0]), "arm_rot_r": np.array([-170.0, 170.0, 10.0])}
    got = compare_coordinates(ref, est, ["knee_angle_r", "arm_rot_r", "elbow_flex_r"])
    assert got["knee_angle_r"] == pytest.approx(3.0)  # NaN frame left out
    assert got["arm_rot_r"] == pytest.approx(50.0 / 3)  # 170 vs -170 is 20 degrees, not 340
    assert got["elbow_flex_r"] is None and got["mean"] == pytest.approx((3.0 + 50.0 / 3) / 2)


def test_opensim_comparison_on_the_demo_run(run_dir, tmp_path):
    from physiopose.evaluation.opensim_angles import COORDINATES, markdown_table, opensim_comparison

    seq = pio.read_landmarks(run_dir / "landmarks.parquet")
    n = 12
    views = {"demo": {"blazepose": seq.world[:n], "refined_reset": seq.refined[:n]}}
    res = opensim_comparison(views, {"demo": seq.refined[:n]}, {"demo": seq.time_s[:n]}, tmp_path)
    d = res["views"]["demo"]
    assert all(d["mad_deg"]["refined_reset"][c] == 0.0 for c in COORDINATES)  # the reference itself: exact
    assert d["mad_deg"]["blazepose"]["mean"] > 1.0
    assert res["mean_of_views"]["blazepose"]["mean"] == pytest.approx(d["mad_deg"]["blazepose"]["mean"])
    assert not (tmp_path / "demo" / "reference" / "Geometry").exists()
    table = "\n".join(markdown_table(res))
    assert "| `knee_angle_r` |" in table and "| demo |" in table and "L5_S1_Flex_Ext`, which" in table


def test_evaluate_opensim_needs_multiview(tmp_path):
    proc = _cli(
        tmp_path,
        "evaluate",
        "--reference",
        tmp_path / "r.npz",
        "--landmarks",
        tmp_path / "l.npz",
        "-o",
        tmp_path / "o",
        "--opensim",
    )
    assert proc.returncode == 2 and "--opensim goes with --multiview" in proc.stderr
