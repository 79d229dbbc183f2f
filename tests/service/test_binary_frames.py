"""The binary frame format of /v1/stream (physiopose.service.wire): offered at start, batches, the same numbers as
refine_sequence, clear close codes for malformed messages, per-frame errors that name the frame."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_protocol import expect_close, open_session, recv

import physiopose
from physiopose.client import Client
from physiopose.engine.angles import ANGLE_NAMES
from physiopose.service import framecheck, wire
from physiopose.service.frames import parse_json_frame


def f32(rec, t0: int, t1: int):
    """Frames t0..t1-1 as float32 (what a binary client sends) and back as float64 (what the server refines)."""
    n = rec.normalized[t0:t1, :, :2].astype(np.float32)
    w = rec.world[t0:t1].astype(np.float32)
    v = rec.visibility[t0:t1].astype(np.float32)
    return n, w, v


def recv_bytes(ws) -> bytes:
    data = ws.recv(timeout=15)
    assert isinstance(data, bytes), data
    return data


# --- the format itself (no server) ---------------------------------------------------------------------------------
def test_frames_round_trip_and_sizes(svc_recording):
    n, w, v = f32(svc_recording, 0, 5)
    n[2] = w[2] = v[2] = np.nan  # no person in frame 2
    data = wire.encode_frames(n, w, v, seq=np.arange(5) + 10, timestamp_s=np.arange(5) / 30.0)
    assert len(data) == wire.frames_size(5, 4) == 8 + 5 * 808
    b = wire.decode_frames(data)
    assert b.count == 5 and b.itemsize == 4 and b.world.flags.writeable
    np.testing.assert_array_equal(b.seq, np.arange(5) + 10)
    np.testing.assert_array_equal(b.normalized, n)
    np.testing.assert_array_equal(b.world, w)
    np.testing.assert_array_equal(b.visibility, v)
    codes, _, bad = framecheck.check_batch(b.seq, b.timestamp_s, b.normalized, b.world, b.visibility)
    assert bad == 0 and codes.tolist() == [0, 0, framecheck.ABSENT, 0, 0]
    d64 = wire.encode_frames(n, w, v, dtype="float64")
    assert len(d64) == wire.frames_size(5, 8)
    np.testing.assert_array_equal(wire.decode_frames(d64).seq, -1)


@pytest.mark.parametrize(
    "mutate,close_code,code",
    [
        (lambda d: d[:-1], 1007, "invalid_binary"),  # one byte short
        (lambda d: d + b"\0" * 8, 1007, "invalid_binary"),  # longer than the header says
        (lambda d: d[:5], 1007, "invalid_binary"),  # shorter than a header
        (lambda d: b"PPF2" + d[4:], 1003, "unsupported_binary"),  # another format / version
        (lambda d: d[:4] + bytes([2]) + d[5:], 1003, "unsupported_dtype"),  # a dtype code that is no float
        (lambda d: d[:5] + bytes([1]) + d[6:], 1007, "invalid_binary"),  # reserved flags
        (lambda d: d[:6] + (0).to_bytes(2, "little") + d[8:], 1007, "invalid_binary"),  # zero frames
    ],
)
def test_malformed_headers(svc_recording, mutate, close_code, code):
    data = wire.encode_frames(*f32(svc_recording, 0, 2))
    with pytest.raises(wire.WireError) as err:
        wire.decode_frames(mutate(data))
    assert err.value.close_code == close_code and err.value.code == code
    assert str(err.value)


def test_too_many_frames_in_a_batch(svc_recording):
    n, w, v = f32(svc_recording, 0, 3)
    data = wire.encode_frames(n, w, v)
    with pytest.raises(wire.WireError, match="1 to 2 frames"):
        wire.decode_frames(data, max_frames=2)


def test_the_checks_name_what_is_wrong(svc_recording):
    n, w, v = f32(svc_recording, 0, 6)
    w[0, 5, 2] = 7.0
    n[1, 3, 0] = np.nan  # one NaN: neither a person nor none
    v[2, 4] = 1.5
    n[3, 0, 1] = np.inf
    seq = np.array([0, 1, 2, 3, 2**60, 5])
    ts = np.array([0.0, 0.1, 0.2, 0.3, 0.4, -1.0])
    codes, where, bad = framecheck.check_batch(seq, ts, n, w, v)
    assert bad == 6
    assert codes.tolist() == [
        framecheck.WORLD_RANGE,
        framecheck.PARTIAL_NAN,
        framecheck.VISIBILITY_RANGE,
        framecheck.NOT_FINITE,
        framecheck.BAD_SEQ,
        framecheck.BAD_TIMESTAMP,
    ]
    msgs = [framecheck.describe(int(codes[k]), where[k], (n[k], w[k], v[k]), int(seq[k]), ts[k]) for k in range(6)]
    assert msgs[0] == "world[5][2]=7 is outside [-5, 5] m"
    assert "normalized[3][0] is NaN but not every value is" in msgs[1]
    assert msgs[2] == "visibility[4]=1.5 is outside [0, 1]"
    assert msgs[3] == "normalized[0][1]=inf: values must be finite"
    assert "seq=" in msgs[4] and "timestamp_s=-1.0" in msgs[5]


def test_json_fast_path_accepts_exactly_valid_frames(svc_recording):
    rec = svc_recording
    good = {
        "type": "frame",
        "seq": 3,
        "timestamp_s": 1,
        "normalized": rec.normalized[0].tolist(),  # with z
        "world": rec.world[0].tolist(),
        "visibility": rec.visibility[0].tolist(),
    }
    f = parse_json_frame(json.dumps(good))
    assert f is not None and f.seq == 3 and f.timestamp_s == 1.0 and f.normalized.shape == (33, 2)
    assert f.normalized.flags.c_contiguous
    np.testing.assert_array_equal(f.normalized, rec.normalized[0, :, :2])
    assert parse_json_frame('{"type": "frame", "seq": 1}').normalized is None
    bad = []
    for key, value in (
        ("seq", True),
        ("seq", 1.0),
        ("seq", 2**53 + 1),
        ("timestamp_s", -0.5),
        ("extra", 1),
        ("world", None),  # some but not all
        ("visibility", [0.5] * 32),
        ("visibility", [True] * 33),
        ("normalized", [["0.5", 0.5]] * 33),
        ("normalized", [[0.5, None]] * 33),
        ("normalized", [[0.5, 0.5, 0.5, 0.5]] * 33),
        ("world", [[0, 0, 6]] * 33),
    ):
        msg = dict(good, **{key: value})
        bad.append(parse_json_frame(json.dumps(msg)))
    assert bad == [None] * len(bad)
    assert parse_json_frame('{"type": "frame", "seq": 1') is None
    assert parse_json_frame('{"type": "start", "fps": 30}') is None


# --- against a server ------------------------------------------------------------------------------------------------
def test_started_offers_the_format(shared_server, svc_recording):
    ws = open_session(shared_server.url, shared_server.keys["A"], svc_recording)
    ws.close()
    c = Client(shared_server.url, shared_server.keys["A"])
    with c.open_stream(30.0, svc_recording.camera) as s:
        offer = s.started["binary"]
        assert offer["version"] == 1 and offer["frames_magic"] == "PPF1" and "float32" in offer["dtypes"]
        assert s.binary and s.max_batch_frames == offer["max_batch_frames"] >= 8
    c.close()


def test_binary_batches_give_refine_sequence_numbers(shared_server, svc_recording):
    rec = svc_recording
    T = 20
    n, w, v = f32(rec, 0, T)
    n[7] = w[7] = v[7] = np.nan  # no person
    ref = physiopose.refine_sequence(
        n.astype(float), w.astype(float), v.astype(float), rec.fps, rec.camera
    )  # the float32 values the client sends, refined in float64 by both
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    got = []
    for t0, t1 in ((0, 1), (1, 6), (6, 14), (14, 20)):  # batches of 1, 5, 8 and 6 frames
        ws.send(wire.encode_frames(n[t0:t1], w[t0:t1], v[t0:t1], seq=np.arange(t0, t1) + 100))
        r = wire.decode_results(recv_bytes(ws))
        assert r["frame"].tolist() == list(range(t0, t1)) and r["seq"].tolist() == list(range(t0 + 100, t1 + 100))
        got.append(r)
    world = np.concatenate([r["world"] for r in got])
    assert world.dtype == np.float32
    np.testing.assert_array_equal(world, ref.world.astype(np.float32))  # NaN rows compare equal
    np.testing.assert_array_equal(np.concatenate([r["camera_frame"] for r in got]), ref.camera_frame.astype(np.float32))
    detected = np.concatenate([r["detected"] for r in got]).astype(bool)
    np.testing.assert_array_equal(detected, ref.detected)
    angles = np.concatenate([r["angles"] for r in got])
    np.testing.assert_array_equal(angles, np.stack([ref.angles[a] for a in ANGLE_NAMES], 1).astype(np.float32))
    ws.send(json.dumps({"type": "end"}))
    assert recv(ws)["type"] == "ended"


def test_float64_batches_are_exact_and_json_frames_mix(shared_server, svc_recording):
    rec = svc_recording
    T = 6
    ref = physiopose.refine_sequence(rec.normalized[:T], rec.world[:T], rec.visibility[:T], rec.fps, rec.camera)
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    ws.send(wire.encode_frames(rec.normalized[:3], rec.world[:3], rec.visibility[:3], dtype="float64"))
    r = wire.decode_results(recv_bytes(ws))
    assert r["world"].dtype == np.float64 and r["seq"].tolist() == [-1, -1, -1]
    np.testing.assert_array_equal(r["world"], ref.world[:3])
    for t in range(3, T):  # JSON text frames on the same session continue the same stream
        ws.send(
            json.dumps(
                {
                    "type": "frame",
                    "seq": t,
                    "normalized": rec.normalized[t, :, :2].tolist(),
                    "world": rec.world[t].tolist(),
                    "visibility": rec.visibility[t].tolist(),
                }
            )
        )
        res = recv(ws)
        assert res["frame"] == t
        np.testing.assert_array_equal(np.array(res["world"]), ref.world[t])
    ws.close()


def test_bad_frames_in_a_batch_are_rejected_one_by_one(shared_server, svc_recording):
    rec = svc_recording
    n, w, v = f32(rec, 0, 4)
    w[1, 5, 2] = 7.0
    v[2, 0] = -0.5
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    ws.send(wire.encode_frames(n, w, v, seq=np.arange(4)))
    errors = [recv(ws), recv(ws)]
    assert [(e["type"], e["code"], e["seq"], e["fatal"]) for e in errors] == [
        ("error", "invalid_frame", 1, False),
        ("error", "invalid_frame", 2, False),
    ]
    assert errors[0]["message"] == "frame 1 of the batch of 4: world[5][2]=7 is outside [-5, 5] m"
    r = wire.decode_results(recv_bytes(ws))
    assert r["seq"].tolist() == [0, 3] and r["frame"].tolist() == [0, 1]  # the others refined as if sent alone
    # the stream goes on
    ws.send(wire.encode_frames(n[:1], w[:1], v[:1], seq=[9]))
    assert wire.decode_results(recv_bytes(ws))["frame"].tolist() == [2]
    ws.close()


@pytest.mark.parametrize(
    "mutate,close_code,code",
    [
        (lambda d: d[:-4], 1007, "invalid_binary"),
        (lambda d: d[:4] + bytes([3]) + d[5:], 1003, "unsupported_dtype"),
        (lambda d: b"GIF8" + d[4:], 1003, "unsupported_binary"),
    ],
)
def test_malformed_binary_messages_close_with_a_clear_code(shared_server, svc_recording, mutate, close_code, code):
    rec = svc_recording
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    ws.send(mutate(wire.encode_frames(*f32(rec, 0, 2))))
    got, reason, messages = expect_close(ws)
    assert got == close_code and reason.startswith(code), (got, reason)
    assert messages[-1]["fatal"] is True and messages[-1]["code"] == code


def test_binary_frames_before_start_are_a_protocol_error(shared_server, svc_recording):
    from test_protocol import ws_url
    from websockets.sync.client import connect

    ws = connect(
        ws_url(shared_server.url), additional_headers={"Authorization": f"Bearer {shared_server.keys['A']}"}
    ).__enter__()
    ws.send(wire.encode_frames(*f32(svc_recording, 0, 1)))
    got, reason, _ = expect_close(ws)
    assert got == 1008 and "protocol_error" in reason


def test_python_client_uses_the_binary_format_and_batches(shared_server, svc_recording):
    rec = svc_recording
    T = 12
    n, w, v = f32(rec, 0, T)
    ref = physiopose.refine_sequence(n.astype(float), w.astype(float), v.astype(float), rec.fps, rec.camera)
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        with c.open_stream(rec.fps, rec.camera, dtype="float32") as s:
            assert s.binary
            first = s.step(n[0], w[0], v[0], 0.0)
            seqs = s.send_batch([(n[t], w[t], v[t], t / rec.fps) for t in range(1, T)])
            assert s.in_flight == T - 1
            frames = [first] + [s.recv() for _ in seqs]
        with c.open_stream(rec.fps, rec.camera, binary=False) as s2:
            assert not s2.binary
            as_json = s2.step(n[0], w[0], v[0])
    assert [f.index for f in frames] == list(range(T)) and [f.seq for f in frames] == list(range(T))
    assert frames[3].time_s == pytest.approx(3 / rec.fps)
    got = np.stack([f.world for f in frames])
    np.testing.assert_array_equal(got.astype(np.float32), ref.world.astype(np.float32))
    np.testing.assert_allclose(as_json.world, frames[0].world, atol=1e-6)
    assert frames[1].latency_s > 0


def test_python_client_default_is_exact(shared_server, svc_recording):
    rec = svc_recording
    ref = physiopose.refine_sequence(rec.normalized[:5], rec.world[:5], rec.visibility[:5], rec.fps, rec.camera)
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        with c.open_stream(rec.fps, rec.camera) as s:
            assert s.binary and s.dtype == "float64"
            s.send_batch([(rec.normalized[t], rec.world[t], rec.visibility[t]) for t in range(5)])
            got = np.stack([s.recv().world for _ in range(5)])
    np.testing.assert_array_equal(got, ref.world)
