"""The service computes what the engine computes: streamed and uploaded recordings == physiopose.refine_sequence."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

import physiopose
from physiopose import io as pio
from physiopose.client import Client, InvalidInput, StreamedFrame
from physiopose.engine.camera import Camera
from physiopose.engine.skeleton import BONE_TYPES


def assert_same(a, b, atol=1e-12):
    np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), rtol=0, atol=atol, equal_nan=True)


def assert_same_result(remote: physiopose.RefinementResult, local: physiopose.RefinementResult) -> None:
    assert isinstance(remote, physiopose.RefinementResult)
    assert_same(remote.world, local.world)
    assert_same(remote.camera_frame, local.camera_frame)
    assert set(remote.angles) == set(physiopose.ANGLE_NAMES)
    for k in physiopose.ANGLE_NAMES:
        assert_same(remote.angles[k], local.angles[k])
    assert_same(remote.ratio_history, local.ratio_history)
    assert_same(remote.bone_ratios.ratios, local.bone_ratios.ratios)
    assert_same(remote.bone_ratios.variances, local.bone_ratios.variances, atol=1e-15)
    np.testing.assert_array_equal(remote.bone_ratios.n_updates, local.bone_ratios.n_updates)
    np.testing.assert_array_equal(remote.detected, local.detected)
    np.testing.assert_array_equal(remote.swapped, local.swapped)
    np.testing.assert_array_equal(remote.iterations, local.iterations)
    assert_same(remote.cost, local.cost)
    assert remote.camera == local.camera
    assert remote.fps == local.fps


def test_streamed_recording_equals_refine_sequence(shared_server, svc_recording):
    rec = svc_recording
    local = physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        frames = list(
            c.stream(zip(rec.normalized, rec.world, rec.visibility, strict=True), fps=rec.fps, camera=rec.camera)
        )
    assert len(frames) == len(rec.visibility)
    assert all(isinstance(f, StreamedFrame) for f in frames)
    assert [f.index for f in frames] == list(range(len(frames)))
    np.testing.assert_array_equal([f.detected for f in frames], local.detected)
    assert not frames[71].detected and np.isnan(frames[71].world).all()
    assert_same(np.stack([f.world for f in frames]), local.world)
    assert_same(np.stack([f.camera_frame for f in frames]), local.camera_frame)
    assert_same(np.stack([f.bone_ratios for f in frames]), local.ratio_history)
    np.testing.assert_array_equal(np.array([f.swapped for f in frames]), local.swapped)
    for k in physiopose.ANGLE_NAMES:
        assert_same([f.angles[k] for f in frames], local.angles[k])


def test_stream_step_by_step_and_landmark_file(shared_server, svc_recording, tmp_path):
    """A Parquet landmark file streamed by path (camera from its image size) == refine_sequence with that camera."""
    rec = svc_recording
    n = 60
    path = tmp_path / "walk.parquet"
    pio.write_landmarks(
        path,
        {
            "time_s": np.arange(n) / rec.fps,
            pio.SOURCE_NORMALIZED: rec.normalized[:n],
            pio.SOURCE_WORLD: rec.world[:n],
            "visibility": rec.visibility[:n],
        },
        width=rec.camera.width,
        height=rec.camera.height,
    )
    cam = Camera.from_fov(rec.camera.width, rec.camera.height)
    fps = pio.read_landmarks(path).fps  # estimated from the times, as the client does (30.000000000000007)
    local = physiopose.refine_sequence(rec.normalized[:n], rec.world[:n], rec.visibility[:n], fps, cam)
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        frames = list(c.stream(path))
        assert_same(np.stack([f.world for f in frames]), local.world)
        assert frames[5].time_s == pytest.approx(5 / rec.fps)
        # the same through the synchronous per-frame API
        s = c.open_stream(fps, cam)
        assert s.limits["max_message_bytes"] > 0 and not s.resumed
        for t in range(10):
            fr = s.step(rec.normalized[t], rec.world[t], rec.visibility[t], timestamp_s=t / rec.fps)
            assert_same(fr.world, local.world[t])
            assert fr.latency_s > 0
        ended = s.end()
        assert ended["frames"] == 10 and ended["stored"] is False  # anonymous session: nothing stored


def test_client_refine_sequence_equals_local(shared_server, svc_recording):
    rec = svc_recording
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        remote = c.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
        assert_same_result(
            remote, physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
        )
        # unknown camera (estimated from the landmarks), 2-column normalized, height and reused ratios
        state = remote.bone_ratios
        n2 = rec.normalized[:50, :, :2]
        remote = c.refine_sequence(n2, rec.world[:50], rec.visibility[:50], 30.0, bone_ratios=state, height_m=1.8)
        local = physiopose.refine_sequence(
            n2,
            rec.world[:50],
            rec.visibility[:50],
            30.0,
            bone_ratios=physiopose.BoneRatioState.from_dict(state.to_dict()),
            height_m=1.8,
        )
        assert_same_result(remote, local)
        # the engine's own input errors come back as ValueError
        bad = rec.world[:10].copy()
        bad[3, 5, 0] = np.nan
        with pytest.raises(ValueError, match="NaN in some landmarks"):
            c.refine_sequence(rec.normalized[:10], bad, rec.visibility[:10], 30.0)
        with pytest.raises(InvalidInput):
            c.refine_sequence(rec.normalized[:10], rec.world[:10], rec.visibility[:10], 10.0)


def test_post_refine_raw_landmark_json_and_parquet(shared_server, svc_recording, tmp_path):
    rec = svc_recording
    n = 40
    seq = pio.LandmarkSequence(
        time_s=np.arange(n) / 30.0,
        normalized=rec.normalized[:n],
        world=rec.world[:n],
        visibility=rec.visibility[:n],
        fps=30.0,
    )
    jpath = pio.write_landmarks_json(tmp_path / "rec.json", seq)
    ppath = pio.write_landmarks(tmp_path / "rec.parquet", seq)
    local = physiopose.refine_sequence(rec.normalized[:n], rec.world[:n], rec.visibility[:n], 30.0, rec.camera)
    cam = rec.camera
    q = f"fps=30.0&width={cam.width}&height={cam.height}&fx={cam.fx!r}&fy={cam.fy!r}&cx={cam.cx!r}&cy={cam.cy!r}"
    headers = {"Authorization": f"Bearer {shared_server.keys['A']}"}
    for path, ctype in ((jpath, "application/json"), (ppath, "application/vnd.apache.parquet")):
        r = httpx.post(
            f"{shared_server.url}/v1/refine?{q}",
            content=path.read_bytes(),
            headers={**headers, "Content-Type": ctype},
            timeout=60,
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["n_frames"] == n and body["stored"] is False
        world = np.array(body["world"], dtype=float)
        assert_same(world, local.world)
        assert set(body["bone_ratios"]["ratios"]) == set(BONE_TYPES)
    # malformed bodies: clear 4xx, never a 500
    bad = [
        (b"{not json", "application/json", 422),
        (
            json.dumps({"frames": [{"time_s": 0, "pose_landmarks": [{"x": 1, "y": 2, "z": 3}]}]}).encode(),
            "application/json",
            422,
        ),
        (b"PAR1garbage", "application/vnd.apache.parquet", 422),
        (b"\x89PNG\r\n\x1a\n", "image/png", 415),
        (jpath.read_bytes(), "video/mp4", 415),
    ]
    for content, ctype, expected in bad:
        r = httpx.post(
            f"{shared_server.url}/v1/refine", content=content, headers={**headers, "Content-Type": ctype}, timeout=30
        )
        assert r.status_code == expected, (ctype, r.status_code, r.text)
        assert isinstance(r.json()["detail"], str)
