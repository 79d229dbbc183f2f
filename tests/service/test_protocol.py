"""Malformed messages are rejected cleanly: an error message and the stream goes on, or a proper close code."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from fake_clock import FakeClock, wait_for
from service_helpers import ThreadServer, make_key
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

import physiopose


def ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def frame_msg(rec, t: int, **extra) -> dict:
    msg = {
        "type": "frame",
        "seq": t,
        "normalized": rec.normalized[t, :, :2].tolist(),
        "world": rec.world[t].tolist(),
        "visibility": rec.visibility[t].tolist(),
    }
    msg.update(extra)
    return msg


def recv(ws) -> dict:
    return json.loads(ws.recv(timeout=15))


def kind(reply: dict) -> str:
    """``result``, or the code of an error."""
    return reply["type"] if reply["type"] == "result" else reply["code"]


def expect_close(ws) -> tuple[int, str, list]:
    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=15)))
    except ConnectionClosed as exc:
        assert exc.rcvd is not None, "no close frame from the server"
        return exc.rcvd.code, exc.rcvd.reason, messages


def open_session(url: str, key: str, rec, **start):
    ws = connect(ws_url(url), additional_headers={"Authorization": f"Bearer {key}"}, max_size=None).__enter__()
    ws.send(json.dumps({"type": "start", "fps": rec.fps, "camera": rec.camera.to_dict(), **start}))
    started = recv(ws)
    assert started["type"] == "started", started
    return ws


def test_bad_frames_are_rejected_and_the_stream_continues(shared_server, svc_recording):
    rec = svc_recording
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    good = frame_msg(rec, 0)
    nan_text = json.dumps(good).replace(json.dumps(good["world"][12][1]), "NaN", 1)
    assert "NaN" in nan_text
    null_world = json.loads(json.dumps(good))
    null_world["world"][11][2] = None
    bad_messages = [
        ("32 landmarks", {**good, "world": good["world"][:32]}, "invalid_frame", "world"),
        ("point of 2", {**good, "world": [p[:2] for p in good["world"]]}, "invalid_frame", "world[0]"),
        ("NaN where visible", nan_text, "invalid_frame", "finite"),
        ("null coordinate", null_world, "invalid_frame", "world[11][2]"),
        ("string number", {**good, "visibility": ["0.9"] * 33}, "invalid_frame", "visibility[0]"),
        ("boolean", {**good, "normalized": [[True, 0.5]] * 33}, "invalid_frame", "normalized[0][0]"),
        ("visibility > 1", {**good, "visibility": [1.5] * 33}, "invalid_frame", "visibility[0]"),
        ("world in km", {**good, "world": [[1000.0, 0.0, 0.0]] * 33}, "invalid_frame", "world[0][0]"),
        ("world without normalized", {**good, "normalized": None}, "invalid_frame", "none of them"),
        ("unknown key", {**good, "image": "base64..."}, "invalid_frame", "image"),
        ("unknown type", {"type": "video", "data": "..."}, "invalid_message", "type"),
        ("type not a string", {"type": ["frame"], "seq": 3}, "invalid_message", "type"),
        ("not an object", [1, 2, 3], "invalid_message", ""),
        ("a JSON string", '"hello"', "invalid_message", ""),
    ]
    for name, msg, code, fragment in bad_messages:
        ws.send(msg if isinstance(msg, str) else json.dumps(msg))
        reply = recv(ws)
        assert reply["type"] == "error", (name, reply)
        assert reply["code"] == code, (name, reply)
        assert reply["fatal"] is False
        assert fragment in reply["message"], (name, reply["message"])
        if isinstance(msg, dict) and msg.get("type") == "frame":
            assert reply["seq"] == 0, name
    # the stream is still alive, and nothing was refined by the rejected frames
    local = physiopose.refine_sequence(rec.normalized[:3], rec.world[:3], rec.visibility[:3], rec.fps, rec.camera)
    for t in range(3):
        ws.send(json.dumps(frame_msg(rec, t, timestamp_s=t / 30)))
        res = recv(ws)
        assert res["type"] == "result" and res["frame"] == t and res["seq"] == t
        np.testing.assert_allclose(np.array(res["world"]), local.world[t], rtol=0, atol=1e-12)
    # time going backwards
    ws.send(json.dumps(frame_msg(rec, 3, timestamp_s=0.01)))
    reply = recv(ws)
    assert reply["code"] == "invalid_frame" and "increase" in reply["message"]
    # a frame without a person is answered
    ws.send(json.dumps({"type": "frame", "seq": 9, "normalized": None, "world": None, "visibility": None}))
    res = recv(ws)
    assert res["type"] == "result" and res["detected"] is False and res["world"] is None
    # a second start is a protocol violation: fatal, 1008
    ws.send(json.dumps({"type": "start", "fps": 30}))
    code, reason, messages = expect_close(ws)
    assert code == 1008 and "protocol_error" in reason
    assert messages[-1]["fatal"] is True


@pytest.mark.parametrize(
    "payload,code,name",
    [
        ('{"type": "frame", "seq": 1, "world": [[0, 0', 1007, "invalid_json"),
        (b"\x00\x01binary", 1003, "unsupported_binary"),
        ("x" * (200 * 1024), 1009, "message_too_big"),
        (
            '{"type": "start", "fps": 30, "camera": {"width": 1280, "height": 720, "pad": "' + "y" * 100_000 + '"}}',
            1009,
            "message_too_big",
        ),
    ],
)
def test_fatal_messages_close_with_the_right_code(shared_server, svc_recording, payload, code, name):
    rec = svc_recording
    ws = open_session(shared_server.url, shared_server.keys["A"], rec)
    ws.send(payload)
    got, reason, messages = expect_close(ws)
    assert got == code, (got, reason)
    assert name in reason
    assert messages and messages[-1]["code"] == name and messages[-1]["fatal"] is True


def test_payload_beyond_the_protocol_limit_closes_1009(shared_server, svc_recording):
    ws = open_session(shared_server.url, shared_server.keys["A"], svc_recording)
    ws.send("z" * (3 * 1024 * 1024))  # beyond uvicorn's ws_max_size: closed by the WebSocket layer itself
    got, _reason, _messages = expect_close(ws)
    assert got == 1009
    # the server is fine afterwards
    assert httpx.get(shared_server.url + "/healthz").status_code == 200


def test_frames_before_start_and_bad_start(shared_server, svc_recording):
    rec = svc_recording
    key = shared_server.keys["A"]
    with connect(ws_url(shared_server.url), additional_headers={"Authorization": f"Bearer {key}"}) as ws:
        # bad starts are answered and may be retried
        for start, fragment in (
            ({"type": "start", "fps": 10}, "too low"),
            ({"type": "start", "fps": "30"}, "fps"),
            ({"type": "start", "fps": 30, "participant_id": "a b"}, "participant_id"),
            ({"type": "start", "fps": 30, "camera": {"width": 640}}, "height"),
            ({"type": "start", "fps": 30, "camera": {"width": 640, "height": 480, "fx": 500}}, "fx, fy, cx, cy"),
            ({"type": "start", "fps": 1000}, "limit"),
        ):
            ws.send(json.dumps(start))
            reply = recv(ws)
            assert reply["type"] == "error" and reply["code"] == "invalid_start", reply
            assert fragment in reply["message"], (start, reply["message"])
        ws.send(json.dumps({"type": "start", "fps": 30}))
        assert recv(ws)["type"] == "started"
        ws.send(json.dumps({"type": "end"}))
        ended = recv(ws)
        assert ended["type"] == "ended" and ended["frames"] == 0
        code, _, _ = expect_close(ws)
        assert code == 1000
    with connect(ws_url(shared_server.url), additional_headers={"Authorization": f"Bearer {key}"}) as ws:
        ws.send(json.dumps(frame_msg(rec, 0)))
        code, reason, _ = expect_close(ws)
        assert code == 1008 and "start" in reason


@pytest.fixture(scope="module")
def warm_engine():
    """The engine compiled, or loaded from numba's cache, in this process: an in-process server's first frame
    would otherwise hold its event loop for that (8 s from the cache on a busy machine, a minute cold), longer than
    the guards on the replies."""
    from physiopose.service.app import warm_up

    warm_up()


def test_stream_limits(db_url, svc_recording, warm_engine):
    """Per-stream frame-rate cap, streams per key, consecutive errors and idle timeout (in-process server on a
    clock that only the test moves: the counts are exact and nothing waits for time to pass)."""
    rec = svc_recording
    key = make_key(db_url, "t")
    clock = FakeClock()
    with ThreadServer(
        db_url,
        clock=clock,
        max_frame_rate=20.0,
        rate_burst_s=1.0,
        max_streams_per_key=2,
        max_consecutive_errors=15,
        idle_timeout_s=2.5,
        warmup=False,
        max_upload_bytes=10_000,
        # the fair share's usage cannot decay on a clock that stands still, and the first frame's compilation can
        # be a second of CPU: admission would refuse the next streams (1013). Not what this test is about.
        worker_busy_share=0.0,
    ) as srv:
        # frame-rate cap: a burst beyond the bucket (20 frames) is rejected frame by frame, the stream continues
        ws = open_session(srv.url, key, rec)
        for t in range(30):
            ws.send(json.dumps(frame_msg(rec, t)))
        kinds = [kind(recv(ws)) for _ in range(30)]
        assert kinds == ["result"] * 20 + ["rate_limited"] * 10, kinds
        clock.advance(1.0)  # a second refills 20 tokens
        for t in range(30, 51):
            ws.send(json.dumps(frame_msg(rec, t)))
        kinds = [kind(recv(ws)) for _ in range(21)]
        assert kinds == ["result"] * 20 + ["rate_limited"], kinds
        # a second stream is allowed, a third is not (2 per key)
        ws2 = open_session(srv.url, key, rec)
        with connect(ws_url(srv.url), additional_headers={"Authorization": f"Bearer {key}"}) as ws3:
            code, reason, _ = expect_close(ws3)
            assert code == 1008 and "too_many_streams" in reason
        ws2.send(json.dumps({"type": "end"}))
        expect_close(ws2)
        ws4 = open_session(srv.url, key, rec)  # the slot is free again
        # too many consecutive rejected messages close the stream
        for _ in range(15):
            ws4.send(json.dumps({"type": "frame", "seq": 1, "world": []}))
        code, reason, messages = expect_close(ws4)
        assert code == 1008 and "too_many_errors" in reason
        assert [m["code"] for m in messages] == ["invalid_frame"] * 15 + ["too_many_errors"]
        # idle timeout: once the other streams are gone and ws waits for its next message (since its last frame,
        # 1 s on the clock), 2.5 s later it is closed
        wait_for(lambda: clock.pending("timeout") == [clock.monotonic() + 2.5], what="ws alone waiting")
        clock.advance(2.5)
        code, reason, _ = expect_close(ws)
        assert code == 1008 and reason == "idle_timeout: no message for 2.5 s"
        # upload cap of POST /v1/refine
        r = httpx.post(
            srv.url + "/v1/refine",
            content=b"[" + b" " * 20_000 + b"]",
            headers={"Authorization": f"Bearer {key}", "Content-Type": "application/json"},
        )
        assert r.status_code == 413
