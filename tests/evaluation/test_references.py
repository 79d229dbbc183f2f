import numpy as np
import pytest

from physiopose.engine.skeleton import JOINTS, LANDMARK_NAMES
from physiopose.evaluation import references as datasets
from physiopose.io import write_trc

OPENPOSE = {
    11: "LShoulder",
    12: "RShoulder",
    13: "LElbow",
    14: "RElbow",
    15: "LWrist",
    16: "RWrist",
    23: "LHip",
    24: "RHip",
    25: "LKnee",
    26: "RKnee",
    27: "LAnkle",
    28: "RAnkle",
    0: "Nose",
}


@pytest.fixture()
def truth(short_recording):
    return short_recording.true_world.copy(), short_recording.fps


def test_default_mapping_knows_common_names():
    names = ["LShoulder", "R_Elbow", "left_wrist", "RightKnee", "ankle_l", "Neck", "CLAV"]
    m = datasets.default_mapping(names)
    assert m == {11: ["LShoulder"], 14: ["R_Elbow"], 15: ["left_wrist"], 26: ["RightKnee"], 27: ["ankle_l"]}


def test_custom_mapping_averages_marker_groups():
    pts = np.zeros((2, 3, 3))
    pts[:, 0] = [0.0, 0.0, 0.0]
    pts[:, 1] = [0.2, 0.0, 0.0]
    pts[:, 2] = [5.0, 5.0, 5.0]
    out, m = datasets.map_to_blazepose(pts, ["LKNE", "LKNM", "X"], {"left_knee": ["LKNE", "LKNM"], "X": 0})
    assert np.allclose(out[:, 25], [0.1, 0.0, 0.0])
    assert np.allclose(out[:, 0], 5.0)
    assert np.isnan(out[:, 26]).all()
    with pytest.raises(ValueError):
        datasets.map_to_blazepose(pts, ["LKNE", "LKNM", "X"], {"left_knee": "NOPE"})


def test_trc_round_trip(tmp_path, truth):
    x, fps = truth
    t = np.arange(len(x)) / fps
    names = [OPENPOSE[i] for i in OPENPOSE]
    idx = list(OPENPOSE)
    write_trc(tmp_path / "ref.trc", t, x[:, idx], names, units="mm")
    ref = datasets.load_reference(tmp_path / "ref.trc")
    assert ref.fps == pytest.approx(fps)
    assert np.allclose(ref.time_s, t)
    assert np.allclose(ref.joints[:, idx], x[:, idx], atol=1e-5)  # mm with 6 significant digits
    assert np.isnan(ref.joints[:, 29]).all()
    assert ref.frame == "camera"


def test_c3d_written_at_test_time(tmp_path, truth):
    c3d = pytest.importorskip("c3d")
    x, fps = truth
    idx = list(OPENPOSE)
    labels = [OPENPOSE[i] for i in idx]
    mm = x[:, idx] * 1000.0
    w = c3d.Writer(point_rate=fps, point_units="mm  ")
    w.set_point_labels(labels)
    for f in range(len(x)):
        pts = np.zeros((len(idx), 5), dtype=np.float32)
        pts[:, :3] = mm[f]
        if f == 3:
            pts[0, 3] = -1.0  # invalid marker
        w.add_frames([(pts, np.zeros((0, 0), dtype=np.float32))])
    with open(tmp_path / "ref.c3d", "wb") as fh:
        w.write(fh)
    ref = datasets.load_reference(tmp_path / "ref.c3d")
    assert ref.fps == pytest.approx(fps)
    assert ref.joints.shape == (len(x), 33, 3)
    good = np.ones(len(x), bool)
    good[3] = False
    assert np.allclose(ref.joints[good][:, idx], x[good][:, idx], atol=1e-3)  # float32 mm
    assert np.isnan(ref.joints[3, idx[0]]).all()
    assert np.allclose(ref.time_s, np.arange(len(x)) / fps)


def test_npz_and_csv_joint_arrays(tmp_path, truth):
    x, fps = truth
    np.savez(tmp_path / "a.npz", joints=x * 1000, fps=fps, units="mm")
    ref = datasets.load_reference(tmp_path / "a.npz")
    assert np.allclose(ref.joints, x)
    names = [LANDMARK_NAMES[i] for i in JOINTS]
    header = ["time_s"] + [f"{n}_{a}" for n in names for a in "xyz"]
    rows = [[f"{i / fps}"] + [f"{v}" for v in x[i, JOINTS].ravel()] for i in range(len(x))]
    rows[2][4] = ""
    (tmp_path / "a.csv").write_text("\n".join(",".join(r) for r in [header] + rows) + "\n")
    ref = datasets.load_reference(tmp_path / "a.csv")
    assert np.allclose(ref.joints[:, JOINTS][np.arange(len(x)) != 2], x[:, JOINTS][np.arange(len(x)) != 2])
    assert np.isnan(ref.joints[2, JOINTS[1]]).all()
    assert ref.fps == pytest.approx(fps)


def test_multiview_reference_npz_by_view():
    from pathlib import Path

    p = Path(__file__).resolve().parents[2] / "data" / "reference" / "pose2sim-single" / "reference.npz"
    if not p.is_file():
        pytest.skip("development reference not present")
    ref = datasets.load_reference(p, view="cam02")
    assert ref.frame == "camera" and ref.joints.shape == (100, 33, 3) and ref.fps == 60.0
    with pytest.raises(ValueError, match="choose a view"):
        datasets.load_reference(p)


def test_time_offset_recovered_on_a_shifted_signal():
    fps = 60.0
    t = np.arange(300) / fps
    rng = np.random.default_rng(1)

    def sig(tt):
        return np.stack(
            [np.sin(2 * np.pi * 0.7 * tt) + 0.5 * np.sin(2 * np.pi * 1.9 * tt + 1), np.cos(2 * np.pi * 1.3 * tt)],
            axis=1,
        )

    true_offset = 0.4217
    est = sig(t) + rng.normal(0, 0.02, (len(t), 2))
    ref_t = np.arange(-60, 360) / 100.0 + 0.003  # another rate and clock
    ref = sig(ref_t - true_offset)
    # reference(t + offset) == estimate(t)
    got = datasets.estimate_time_offset(t, est, ref_t, ref)
    assert got == pytest.approx(true_offset, abs=0.25 / fps)


def test_reference_offset_from_body_angles(truth):
    x, fps = truth
    t = np.arange(len(x)) / fps
    ref = datasets.JointReference(t[5:] - 5 / fps + 10.0, x[5:], fps)  # starts 5 frames later, clock +10 s
    off = datasets.estimate_reference_offset(t[: len(x) - 5], x[: len(x) - 5], ref)
    assert off == pytest.approx(10.0 - 5 / fps, abs=0.3 / fps)
    aligned, used = datasets.align_reference(ref, t[:30], x[:30], offset_s=None)
    assert used == pytest.approx(10.0 - 5 / fps, abs=0.3 / fps)
    aligned, _ = datasets.align_reference(ref, t[:30], offset_s=10.0 - 5 / fps)
    assert np.isnan(aligned[:4]).all()  # before the reference starts
    assert np.allclose(aligned[5:30], x[5:30], atol=1e-9)


def test_extrinsics_transform_a_known_point():
    a = np.radians(90)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    t = np.array([0.0, 0.0, 3.0])
    p = np.array([[1.0, 0.0, 0.0], [np.nan, 0, 0]])
    out = datasets.apply_extrinsics(p, R, t)
    assert np.allclose(out[0], [0.0, 1.0, 3.0])
    assert np.isnan(out[1]).all()
    ref = datasets.JointReference(np.arange(3) / 30.0, np.zeros((3, 33, 3)), 30.0)
    aligned, _ = datasets.align_reference(ref, np.arange(3) / 30.0, R=R, t=t)
    assert np.allclose(aligned, [0.0, 0.0, 3.0])


def test_extrinsics_from_a_toml_calibration(tmp_path):
    from physiopose.multiview import CalibratedCamera, write_toml_calibration

    R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    cam = CalibratedCamera(
        "cam07",
        np.array([[1000.0, 0, 500], [0, 1000, 400], [0, 0, 1]]),
        np.zeros(4),
        R,
        np.array([0.1, 0.2, 3.0]),
        1000,
        800,
    )
    write_toml_calibration(tmp_path / "c.toml", [cam])
    R2, t2 = datasets.extrinsics_from_calibration(tmp_path / "c.toml", "cam07")
    assert np.allclose(R2, R, atol=1e-6) and np.allclose(t2, [0.1, 0.2, 3.0])


def test_resample_linear_and_nan_outside():
    ts = np.array([0.0, 1.0, 2.0])
    v = np.array([[0.0], [10.0], [20.0]])
    out = datasets.resample(ts, v, np.array([-0.5, 0.0, 0.25, 2.0, 2.5]))
    assert np.isnan(out[0, 0]) and np.isnan(out[4, 0])
    assert np.allclose(out[1:4, 0], [0.0, 2.5, 20.0])


BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT Ankle
    {
      OFFSET 0 -40 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      End Site
      {
        OFFSET 0 0 10
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.02
0 100 0 0 0 0 0 0 0 0 0 0
10 100 0 0 0 0 0 0 90 0 0 0
"""


@pytest.fixture()
def leg_bvh(tmp_path):
    p = tmp_path / "leg.bvh"
    p.write_text(BVH)
    return p


def test_bvh_joint_positions_are_the_hierarchy_forward_kinematics(leg_bvh):
    t, pts, names, rate = datasets.read_bvh(leg_bvh, units="cm")
    assert names == ["Hips", "Knee", "Ankle"] and rate == pytest.approx(50.0)
    np.testing.assert_allclose(t, [0.0, 0.02])
    np.testing.assert_allclose(pts[0], [[0, 1, 0], [0, 0.6, 0], [0, 0.2, 0]], atol=1e-6)
    # frame 2: root moved 10 cm along x; the knee's Xrotation 90 turns the shank (0, -40, 0) into (0, 0, -40)
    np.testing.assert_allclose(pts[1], [[0.1, 1, 0], [0.1, 0.6, 0], [0.1, 0.6, -0.4]], atol=1e-6)


def test_bvh_mapping_reads_only_the_mapped_joints(leg_bvh):
    ref = datasets.load_reference(leg_bvh, {"left_knee": "Knee", "left_ankle": "Ankle"}, units="cm")
    assert ref.frame == "lab" and ref.fps == pytest.approx(50.0)
    np.testing.assert_allclose(ref.joints[1, LANDMARK_NAMES.index("left_ankle")], [0.1, 0.6, -0.4], atol=1e-6)
    assert np.isnan(ref.joints[:, LANDMARK_NAMES.index("left_hip")]).all()


def test_bvh_unknown_joints_and_units_are_refused(leg_bvh):
    with pytest.raises(ValueError, match=r"no joints \['Toe'\]"):
        datasets.read_bvh(leg_bvh, joints=["Toe"])
    with pytest.raises(ValueError, match="units must be one of"):
        datasets.read_bvh(leg_bvh, units="furlong")


def test_a_broken_bvh_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "bad.bvh"
    bad.write_text(BVH.replace("Frame Time: 0.02\n", "").split("MOTION")[0] + "MOTION\nFrames: x\n")
    with pytest.raises(ValueError, match="bad.bvh: not a readable BVH file"):
        datasets.read_bvh(bad)
