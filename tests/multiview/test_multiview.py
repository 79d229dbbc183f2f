"""Tests of physiopose.multiview: calibration readers, robust triangulation, leave-one-out reference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cv2")

from physiopose.engine.camera import Camera  # noqa: E402
from physiopose.engine.skeleton import JOINTS, MIRROR, swap_labels  # noqa: E402
from physiopose.multiview import (  # noqa: E402
    CalibratedCamera,
    MultiviewReference,
    build_reference,
    read_calibration,
    read_qualisys_calibration,
    read_toml_calibration,
    triangulate,
    write_toml_calibration,
)

DATA = Path("/work/shared/data")
QCA = DATA / "pose2sim-single" / "Calib.qca.txt"
REPO = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------------------------------------------
# Qualisys reader
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.skipif(not QCA.is_file(), reason="development calibration missing")
def test_qualisys_reader_matches_hand_derived_values() -> None:
    cams = read_qualisys_calibration(QCA)
    assert list(cams) == ["cam01", "cam02", "cam03", "cam04"]
    c = cams["cam01"]
    # values copied by hand from the <camera serial="cam01"> element
    assert c.K[0, 0] == pytest.approx(107599.671875 / 64)
    assert c.K[1, 1] == pytest.approx(107588.828125 / 64)
    assert c.K[0, 2] == pytest.approx(34110.316406 / 64 - 0)  # fov_video left = 0
    assert c.K[1, 2] == pytest.approx(60680.792969 / 64 - 0)  # fov_video top = 0
    assert (c.width, c.height) == (1088, 1920)  # fov_video right/bottom = 1087/1919
    np.testing.assert_allclose(c.dist, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])
    M = np.array(
        [
            [0.5536380477336265, 0.8046719867383512, 0.2144479094331626],
            [-0.4345300743838753, 0.05946489349975602, 0.8986921279821063],
            [0.7104002579937896, -0.5907342212870501, 0.3825762057979294],
        ]
    )
    np.testing.assert_allclose(c.R, np.diag([1, -1, -1]) @ M, atol=1e-12)
    C = np.array([1460.2323709212087, -1909.1590482454608, 1896.5058524092062]) / 1000
    np.testing.assert_allclose(c.center, C, atol=1e-9)
    np.testing.assert_allclose(c.t, -c.R @ C, atol=1e-12)
    for cam in cams.values():
        assert np.linalg.det(cam.R) == pytest.approx(1.0, abs=1e-6)
        # every camera looks at the capture volume around the lab origin (in front of it, a few metres away)
        z = cam.world_to_camera(np.array([0.0, 0.0, 1.0]))[2]
        assert 2.0 < z < 6.0
    cam = c.to_camera()
    assert isinstance(cam, Camera) and cam.fx == pytest.approx(c.K[0, 0]) and cam.width == 1088
    assert cams["cam03"].K[0, 0] == pytest.approx(107622.296875 / 64)


_QCA_TEMPLATE = """<?xml version='1.0' encoding='ASCII'?>
<calibration><cameras>
<camera serial="A">
  <fov_video bottom="{bottom}" left="{left}" right="{right}" top="{top}"/>
  <transform r11="1" r12="0" r13="0" r21="0" r22="0" r23="1" r31="0" r32="-1" r33="0" x="100" y="-3000" z="1500"/>
  <intrinsic centerPointU="32000" centerPointV="64000" focalLengthU="96000" focalLengthV="96064"
    radialDistortion1="0.01" radialDistortion2="0.02" radialDistortion3="0.0"
    tangentalDistortion1="0.001" tangentalDistortion2="0.002"/>
</camera>
</cameras></calibration>
"""


def test_qualisys_fov_video_offset(tmp_path: Path) -> None:
    path = tmp_path / "c.qca.txt"
    path.write_text(_QCA_TEMPLATE.format(left=10, top=20, right=1009, bottom=1919))
    cam = read_qualisys_calibration(path)["A"]
    assert cam.K[0, 2] == pytest.approx(32000 / 64 - 10)
    assert cam.K[1, 2] == pytest.approx(64000 / 64 - 20)
    assert cam.K[0, 0] == pytest.approx(1500.0) and cam.K[1, 1] == pytest.approx(1501.0)
    assert (cam.width, cam.height) == (1000, 1900)
    np.testing.assert_allclose(cam.center, [0.1, -3.0, 1.5])
    # the camera sits at y = -3 m looking along +y (towards the origin): the origin is in front of it
    assert cam.world_to_camera(np.zeros(3))[2] == pytest.approx(3.0)


def test_qualisys_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_qualisys_calibration(tmp_path / "missing.qca.txt")
    bad = tmp_path / "bad.qca.txt"
    bad.write_text("not xml at all")
    with pytest.raises(ValueError, match="not a Qualisys"):
        read_qualisys_calibration(bad)
    empty = tmp_path / "empty.qca.txt"
    empty.write_text("<calibration><cameras/></calibration>")
    with pytest.raises(ValueError, match="no <camera>"):
        read_qualisys_calibration(empty)
    partial = tmp_path / "partial.qca.txt"
    partial.write_text(_QCA_TEMPLATE.format(left=0, top=0, right=99, bottom=99).replace('x="100" ', ""))
    with pytest.raises(ValueError, match="'x'"):
        read_qualisys_calibration(partial)


# ---------------------------------------------------------------------------------------------------------------
# TOML
# ---------------------------------------------------------------------------------------------------------------
def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World→camera rotation of a camera at ``center`` looking at ``target`` with world +z up (image y down)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def _rig(n: int = 4, radius: float = 4.0) -> list[CalibratedCamera]:
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n + 0.3
        C = np.array([radius * np.cos(a), radius * np.sin(a), 1.2 + 0.1 * i])
        R = _look_at(C, np.array([0.0, 0.0, 1.0]))
        K = np.array([[1500.0 + 10 * i, 0, 540.0 + i], [0, 1500.0 + 10 * i, 960.0 - i], [0, 0, 1]])
        dist = np.array([-0.05, 0.1, 0.001, -0.001, 0.0])
        cams.append(CalibratedCamera(f"cam{i + 1:02d}", K, dist, R, -R @ C, 1080, 1920))
    return cams


def test_toml_round_trip(tmp_path: Path) -> None:
    cams = _rig(3)
    path = tmp_path / "calib.toml"
    write_toml_calibration(path, {c.name: c for c in cams})
    back = read_toml_calibration(path)
    assert list(back) == [c.name for c in cams]
    for c in cams:
        b = back[c.name]
        np.testing.assert_allclose(b.K, c.K)
        np.testing.assert_allclose(b.R, c.R, atol=1e-12)
        np.testing.assert_allclose(b.t, c.t)
        np.testing.assert_allclose(b.dist, c.dist)
        assert (b.width, b.height, b.fisheye) == (c.width, c.height, False)


def test_toml_pose2sim_format(tmp_path: Path) -> None:
    text = """
[cam_01]
name = "cam_01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1681.2, 0.0, 533.0], [ 0.0, 1681.1, 948.1], [ 0.0, 0.0, 1.0]]
distortions = [ -0.046, 0.14, 0.0006, 0.0007]
rotation = [ 0.0, 0.0, 1.5707963267948966]
translation = [ 0.5, -0.2, 3.0]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""
    path = tmp_path / "Calib.toml"
    path.write_text(text)
    cams = read_toml_calibration(path)
    assert list(cams) == ["cam_01"]
    c = cams["cam_01"]
    np.testing.assert_allclose(c.R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(c.t, [0.5, -0.2, 3.0])
    assert (c.width, c.height) == (1088, 1920) and c.K[0, 2] == 533.0
    bad = tmp_path / "bad.toml"
    bad.write_text("[cam]\nmatrix = [[1,0,0],[0,1,0],[0,0,1]]\n")
    with pytest.raises(ValueError, match="missing keys"):
        read_toml_calibration(bad)


# ---------------------------------------------------------------------------------------------------------------
# triangulation
# ---------------------------------------------------------------------------------------------------------------
def _synthetic_people(T: int, seed: int = 0) -> np.ndarray:
    """``(T, 33, 3)`` world points: a rough standing body (left side at +y) that drifts and wobbles."""
    rng = np.random.default_rng(seed)
    base = rng.uniform([-0.15, -0.05, 0.0], [0.15, 0.25, 1.8], size=(33, 3))
    left = np.arange(1, 33, 2)
    left = left[MIRROR[left] != left]
    base[MIRROR[left]] = base[left] * [1, -1, 1]  # mirror images across the sagittal plane
    base[MIRROR[left], 1] -= 0.05
    drift = np.linspace(0, 0.5, T)[:, None, None] * np.array([1.0, 0.3, 0.0])
    wobble = 0.03 * rng.standard_normal((T, 33, 3))
    return base[None] + drift + wobble


def _project_all(cams: list[CalibratedCamera], X: np.ndarray) -> np.ndarray:
    return np.stack([c.project(X) for c in cams])  # (V, T, 33, 2)


def test_triangulation_recovers_exact_points() -> None:
    cams = _rig()
    X = _synthetic_people(10)
    res = triangulate(_project_all(cams, X), None, cams)
    np.testing.assert_allclose(res.points, X, atol=1e-6)
    assert not res.swaps.any()
    assert res.used.all()
    assert np.nanmax(res.reproj_px) < 1e-4


def test_triangulation_with_swapped_view_noise_and_outlier() -> None:
    cams = _rig()
    T = 20
    X = _synthetic_people(T, seed=1)
    rng = np.random.default_rng(2)
    pix = _project_all(cams, X) + rng.normal(0.0, 1.0, size=(4, T, 33, 2))
    vis = rng.uniform(0.5, 1.0, size=(4, T, 33))
    truth = np.zeros((4, T, 2), dtype=bool)
    truth[1, 3:9, 0] = True  # view 2: upper body swapped on frames 3-8
    truth[1, 5:13, 1] = True  # and lower body on frames 5-12
    truth[3, 15:18, :] = True  # view 4: both on frames 15-17
    for v in range(4):
        for t in range(T):
            pix[v, t] = swap_labels(pix[v, t], bool(truth[v, t, 0]), bool(truth[v, t, 1]))
            vis[v, t] = swap_labels(vis[v, t], bool(truth[v, t, 0]), bool(truth[v, t, 1]), axis=-1)
    pix[2, 7, 25] += [250.0, -120.0]  # a gross error on view 3's left knee in frame 7
    res = triangulate(pix, vis, cams)
    np.testing.assert_array_equal(res.swaps, truth)
    err = np.linalg.norm(res.points - X, axis=-1)
    assert np.median(err) < 0.005 and err.max() < 0.02  # 1 px at 4 m and f=1500 px is ~3 mm
    assert not res.used[2, 7, 25] and res.used.mean() > 0.99
    assert res.reproj_px[2, 7, 25] > 100
    used_err = res.reproj_px[res.used]
    assert np.median(used_err) < 2.0
    # without swap resolution the swapped frames are visibly wrong
    naive = triangulate(pix, vis, cams, resolve_swaps=False, outlier_factor=0)
    assert np.linalg.norm(naive.points[5:9] - X[5:9], axis=-1).mean() > 5 * err[5:9].mean()


def test_triangulation_missing_views_and_bad_input() -> None:
    cams = _rig(3)
    X = _synthetic_people(4)
    pix = _project_all(cams, X)
    pix[0, 1] = np.nan  # view 1 lost the person in frame 1
    pix[1, 1, :5] = np.nan  # view 2 lost the face too: those landmarks have a single view left
    res = triangulate(pix, None, cams)
    assert np.all(np.isnan(res.points[1, :5]))
    np.testing.assert_allclose(res.points[1, 5:], X[1, 5:], atol=1e-5)
    np.testing.assert_allclose(res.points[0], X[0], atol=1e-5)
    with pytest.raises(ValueError, match=r"\(V, T, J, 2\)"):
        triangulate(pix[0], None, cams)
    with pytest.raises(ValueError, match="cameras"):
        triangulate(pix, None, cams[:2])
    with pytest.raises(ValueError, match="visibility"):
        triangulate(pix, np.ones((3, 4, 32)), cams)
    with pytest.raises(ValueError, match="33"):
        triangulate(pix[:, :, :12], None, cams)


def test_calibrated_camera_validation_and_projection() -> None:
    cam = _rig(1)[0]
    X = np.array([[0.1, 0.2, 1.0], [-0.3, 0.0, 1.5]])
    uv = cam.project(X)
    xn = cam.undistort(uv)
    Xc = cam.world_to_camera(X)
    np.testing.assert_allclose(xn, Xc[:, :2] / Xc[:, 2:], atol=1e-6)
    np.testing.assert_allclose(cam.camera_to_world(Xc), X, atol=1e-12)
    with pytest.raises(ValueError, match="rotation"):
        CalibratedCamera("x", cam.K, cam.dist, 2 * cam.R, cam.t, 10, 10)
    with pytest.raises(ValueError, match="3x3"):
        CalibratedCamera("x", np.eye(2), cam.dist, cam.R, cam.t, 10, 10)


# ---------------------------------------------------------------------------------------------------------------
# reference on the development recording (uses the committed BlazePose landmark files)
# ---------------------------------------------------------------------------------------------------------------
@pytest.mark.skipif(
    not (QCA.is_file() and (REPO / "data" / "landmarks" / "pose2sim-single" / "cam01.npz").is_file()),
    reason="development data or landmark files missing",
)
def test_build_reference_pose2sim_single(tmp_path: Path) -> None:
    ref = build_reference(DATA / "pose2sim-single", REPO / "data/landmarks/pose2sim-single", extract_missing=False)
    assert ref.names == ["cam01", "cam02", "cam03", "cam04"]
    T = len(ref.time_s)
    assert T == 100 and ref.world_all.shape == (T, 33, 3)
    stats = ref.stats()
    for n in ref.names:
        assert 5.0 < stats["median_reproj_px"][n] < 20.0
        z = ref.loo[n][:, JOINTS, 2]
        assert ref.loo[n].shape == (T, 33, 3) and np.nanmin(z) > 1.0 and np.nanmax(z) < 8.0
    assert stats["swaps"]["cam02"]["upper"] >= 20 and stats["swaps"]["cam02"]["lower"] >= 20
    for n in ("cam01", "cam03", "cam04"):
        assert stats["swaps"][n]["upper"] + stats["swaps"][n]["lower"] <= 2
    assert stats["bones"]["left_femur"][1] < 0.03  # the reference's bone lengths are stable to a few cm
    assert ref.cameras["cam01"].width == 1080 and ref.cameras["cam03"].width == 1088
    path = tmp_path / "ref.npz"
    ref.save(path)
    back = MultiviewReference.load(path)
    assert back.names == ref.names
    np.testing.assert_allclose(back.loo["cam02"], ref.loo["cam02"], atol=1e-5, equal_nan=True)
    np.testing.assert_array_equal(back.swaps, ref.swaps)
    assert back.camera("cam02").width == 1080


def test_build_reference_looks_nothing_up_in_the_source_tree(tmp_path: Path) -> None:
    """Without ``landmarks_dir`` and with extraction off, the error says what to pass (no repository path used)."""
    rec = tmp_path / "rec"
    rec.mkdir()
    cams = _rig(2)
    write_toml_calibration(rec / "calib.toml", cams)
    for c in cams:
        (rec / f"{c.name}.mp4").write_bytes(b"")
    with pytest.raises(ValueError, match="no landmarks_dir given and extract_missing=False"):
        build_reference(rec, extract_missing=False)
    with pytest.raises(FileNotFoundError, match="landmark file missing"):
        build_reference(rec, tmp_path / "empty", extract_missing=False)
    assert list(read_calibration(rec / "calib.toml")) == [c.name for c in cams]


def test_module_entry_point_needs_an_output_path(capsys) -> None:
    from physiopose.multiview.__main__ import main

    with pytest.raises(SystemExit):
        main(["some-recording"])
    assert "out" in capsys.readouterr().err
