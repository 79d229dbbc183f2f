"""Property-based fuzzing of the service's edge (issue 22): whatever a client sends in REST bodies, query parameters
or WebSocket messages, the answer is a 4xx with a one-line reason or a stream error message, never a 5xx and never
a 1011 close.

Hypothesis generates the inputs: valid-looking numbers at and beyond every edge (0, tiny and huge floats, NaN and
Infinity written as JSON, integers beyond 64 bits), wrong types and shapes, unknown keys. The examples are bounded
and derandomised (the same inputs on every run, no example database), so the suite is deterministic and runs in CI
with the rest. The app runs in process (Starlette's TestClient, the real routers, a real SQLite file).
"""

from __future__ import annotations

import json
import math
import urllib.parse

import numpy as np
import pytest

pytest.importorskip("hypothesis")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from service_helpers import make_key  # noqa: E402

import physiopose  # noqa: E402
from physiopose import io as pio  # noqa: E402
from physiopose.engine.skeleton import BONE_TYPES, FIXED_BONE_TYPE_INDEX  # noqa: E402

FUZZ = settings(
    max_examples=60,
    derandomize=True,  # a fixed sequence of examples: the same run every time
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
)
MAX_DETAIL = 300
FIXED = FIXED_BONE_TYPE_INDEX  # the nine fixed bones' types (one entry per side)
ALLOWED_CLOSES = {1000, 1003, 1007, 1008, 1009}


@pytest.fixture(scope="module")
def client(tmp_path_factory, svc_recording):
    from fastapi.testclient import TestClient

    from physiopose.service.app import create_app

    tmp = tmp_path_factory.mktemp("fuzz")
    db_url = f"sqlite:///{tmp / 'fuzz.sqlite3'}"
    key = make_key(db_url, "fuzz")
    app = create_app(db_url, warmup=False, auth_failures_per_minute=0, max_frame_rate=1e6, max_consecutive_errors=10**6)
    with TestClient(app, raise_server_exceptions=False) as c:
        c.headers["Authorization"] = f"Bearer {key}"
        c.rec = svc_recording
        yield c


def assert_one_line_4xx(r) -> None:
    assert r.status_code < 500, (r.status_code, r.text[:500])
    if r.status_code >= 400:
        detail = r.json()["detail"]
        assert isinstance(detail, str) and detail, r.text[:500]
        assert "\n" not in detail and len(detail) <= MAX_DETAIL, detail[:500]


# --- numbers ------------------------------------------------------------------------------------------------------
edge_floats = st.one_of(
    st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e308, -1e308, 1e-9, 0.5, 1.0, 30.0, 1280.0, 2**53]),
    st.floats(allow_nan=True, allow_infinity=True),
)
edge_ints = st.one_of(
    st.sampled_from([0, -1, 1, 2**31, 2**53, 2**53 + 1, 2**63, 2**64, -(2**64), 10**30]),
    st.integers(),
)
numbers = st.one_of(edge_floats, edge_ints)
scalars = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=20))
json_values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def dumps(value) -> str:
    """JSON as a sloppy client writes it: NaN and Infinity as their JavaScript names, integers of any size."""
    return json.dumps(value, allow_nan=True)


def bone_state(draw_number) -> st.SearchStrategy:
    mapping = st.fixed_dictionaries({t: draw_number for t in BONE_TYPES})
    return st.fixed_dictionaries(
        {"ratios": mapping, "std": mapping},
        optional={"n_updates": st.fixed_dictionaries({t: edge_ints for t in BONE_TYPES})},
    )


ratio_like = st.one_of(edge_floats, st.floats(0.0, 0.3), st.sampled_from([0.0862, 0.1015, 0.1462, 0.1297, 0.0728]))
uniform_states = st.builds(  # every bone the same ratio and std (all 1e-300 was accepted before issue 22)
    lambda r, sd: {"ratios": dict.fromkeys(BONE_TYPES, r), "std": dict.fromkeys(BONE_TYPES, sd)}, ratio_like, ratio_like
)
states = st.one_of(bone_state(ratio_like), uniform_states, json_values)


# --- REST -----------------------------------------------------------------------------------------------------------
participant_ids = st.one_of(
    st.sampled_from(["p01", "p01\n", "p01\r", "p01\x00", "a" * 129, "-x", ".", "..", "p 01", "p%2F01"]),
    st.text(min_size=1, max_size=40),
)


@FUZZ
@given(pid=participant_ids, state=states, wrap=st.booleans())
def test_put_participant_never_5xx(client, pid, state, wrap):
    body = dumps({"bone_ratios": state} if wrap else state)
    r = client.put(
        "/v1/participants/" + urllib.parse.quote(pid, safe=""),
        content=body,
        headers={"Content-Type": "application/json"},
    )
    assert_one_line_4xx(r)
    if r.status_code in (200, 201):  # what is stored is a human state the engine takes: fixed ratios sum to 1
        stored = physiopose.BoneRatioState.from_dict(r.json()["bone_ratios"])
        assert abs(float(stored.ratios[FIXED].sum()) - 1.0) < 0.02, stored


@FUZZ
@given(pid=participant_ids)
def test_get_and_delete_participant_never_5xx(client, pid):
    path = "/v1/participants/" + urllib.parse.quote(pid, safe="")
    assert_one_line_4xx(client.get(path))
    assert_one_line_4xx(client.delete(path))


@pytest.fixture(scope="module")
def small_upload(svc_recording) -> bytes:
    rec = svc_recording
    seq = pio.LandmarkSequence(
        time_s=np.arange(8) / 30.0,
        normalized=rec.normalized[:8],
        world=rec.world[:8],
        visibility=rec.visibility[:8],
        fps=30.0,
    )
    return pio.encode_landmarks_json(seq).encode()


def _param_text(value) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # nan, inf, -inf as a client would type them
    return value if isinstance(value, str) else repr(value) if isinstance(value, float) else str(value)


QUERY_NAMES = ("fps", "width", "height", "hfov_deg", "fx", "fy", "cx", "cy", "height_m", "participant_id", "reset")
query_values = st.one_of(numbers, st.text(max_size=12), st.sampled_from(["true", "false", "1e-300", "1e308", "-0"]))


intrinsics = st.fixed_dictionaries(
    {k: st.one_of(edge_floats, st.floats(-3000, 3000)) for k in ("fx", "fy", "cx", "cy")}
)


@FUZZ
@given(
    query=st.dictionaries(st.sampled_from(QUERY_NAMES), query_values, max_size=7),
    base_camera=st.booleans(),
    full_camera=st.one_of(st.none(), intrinsics),
)
def test_refine_query_parameters_never_5xx(client, small_upload, query, base_camera, full_camera):
    params = {"width": "1280", "height": "720"} if base_camera or full_camera else {}
    params.update({k: _param_text(v) for k, v in {**query, **(full_camera or {})}.items()})
    params["store"] = "false"
    r = client.post(
        "/v1/refine?" + urllib.parse.urlencode(params),
        content=small_upload,
        headers={"Content-Type": "application/json"},
    )
    assert_one_line_4xx(r)
    if r.status_code == 200:
        assert r.json()["n_frames"] == 8


@FUZZ
@given(
    options=st.one_of(
        json_values,
        st.fixed_dictionaries(
            {},
            optional={
                "fps": numbers,
                "camera": st.one_of(
                    json_values,
                    st.fixed_dictionaries(
                        {"width": edge_ints, "height": edge_ints},
                        optional={"fx": numbers, "fy": numbers, "cx": numbers, "cy": numbers, "hfov_deg": numbers},
                    ),
                ),
                "height_m": numbers,
                "bone_ratios": states,
                "store": st.just(False),
            },
        ),
    )
)
def test_refine_multipart_options_never_5xx(client, small_upload, options):
    r = client.post(
        "/v1/refine",
        files={"landmarks": ("rec.json", small_upload, "application/json"), "options": (None, dumps(options))},
    )
    assert_one_line_4xx(r)


# --- WebSocket ------------------------------------------------------------------------------------------------------
cameras = st.one_of(
    st.none(),
    json_values,
    st.fixed_dictionaries(
        {"width": edge_ints, "height": edge_ints},
        optional={"fx": numbers, "fy": numbers, "cx": numbers, "cy": numbers, "hfov_deg": numbers},
    ),
    st.fixed_dictionaries(
        {
            "width": st.just(1280),
            "height": st.just(720),
            "fx": edge_floats,
            "fy": edge_floats,
            "cx": edge_floats,
            "cy": edge_floats,
        }
    ),
)
starts = st.fixed_dictionaries(
    {"type": st.just("start"), "fps": st.one_of(st.just(30.0), numbers)},
    optional={
        "camera": cameras,
        "participant_id": st.one_of(participant_ids, st.none()),
        "height_m": numbers,
        "bone_ratios": states,
        "reset": scalars,
        "store": st.just(False),
    },
)


def frame_messages(rec) -> st.SearchStrategy:
    def landmarks(t: int, scale, swap):
        n = rec.normalized[t][:, :2].tolist()
        w = rec.world[t].tolist()
        v = rec.visibility[t].tolist()
        if scale is not None:
            w = (np.asarray(rec.world[t]) * scale).tolist() if math.isfinite(scale) else [[scale] * 3] * 33
        return (
            {"normalized": n, "world": w, "visibility": v}
            if not swap
            else {"normalized": w, "world": n, "visibility": v}
        )

    good = st.builds(
        lambda t, seq, ts, scale, swap: {"type": "frame", "seq": seq, "timestamp_s": ts, **landmarks(t, scale, swap)},
        st.integers(0, 20),
        st.one_of(st.none(), edge_ints),
        st.one_of(st.none(), edge_floats),
        st.one_of(st.none(), edge_floats),
        st.booleans(),
    )
    return st.one_of(
        good,
        st.builds(
            lambda extra: {"type": "frame", **extra}, st.dictionaries(st.text(max_size=10), json_values, max_size=3)
        ),
        json_values,
    )


def _exchange(ws, text: str):
    """Send one message; the server's answer, or its close code."""
    from starlette.websockets import WebSocketDisconnect

    ws.send_text(text)
    try:
        return json.loads(ws.receive_text())
    except WebSocketDisconnect as exc:
        return exc.code


def _check_reply(reply) -> bool:
    """True if the stream is still open."""
    if isinstance(reply, int):
        assert reply in ALLOWED_CLOSES, f"closed with {reply}"
        return False
    assert reply["type"] in ("started", "result", "error", "ended"), reply
    if reply["type"] == "error":
        assert reply["code"] != "internal_error", reply
        assert "\n" not in reply["message"] and len(reply["message"]) <= MAX_DETAIL, reply
        if reply["fatal"]:
            return False
    return reply["type"] != "ended"


@FUZZ
@given(data=st.data())
def test_stream_messages_never_1011(client, data):
    rec = client.rec
    start = data.draw(starts)
    frames = data.draw(st.lists(frame_messages(rec), max_size=4))
    with client.websocket_connect("/v1/stream") as ws:
        if not _check_reply(_exchange(ws, dumps(start))):
            return
        for frame in frames:
            if not _check_reply(_exchange(ws, dumps(frame))):
                return
        reply = _exchange(ws, dumps({"type": "end"}))
        _check_reply(reply)
