"""Issue 10: no request may exhaust the host, stall other tenants, or leak a key.

One test (or a group) per finding, each failing on the service as it was before the fixes. Real servers: a
``physiopose serve`` subprocess under an address-space limit for the memory attacks, in-process uvicorn servers
for settings that tests need small.
"""

from __future__ import annotations

import io
import json
import os
import socket
import stat
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import httpx
import numpy as np
import pytest
from fake_clock import FakeClock, wait_for
from service_helpers import ServerProcess, ThreadServer, make_key
from sqlalchemy import text
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

import physiopose
from physiopose import io as pio
from physiopose.client import Client
from physiopose.service import auth as auth_mod
from physiopose.service.auth import hash_secret_scrypt, parse_key
from physiopose.service.db import Storage, make_engine
from physiopose.service.settings import ServiceSettings
from physiopose.service.streams import WORKER_HEADER

MiB = 1024 * 1024


def ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def recv(ws) -> dict:
    return json.loads(ws.recv(timeout=20))


def expect_close(ws) -> tuple[int, str, list]:
    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=30)))
    except ConnectionClosed as exc:
        assert exc.rcvd is not None, "no close frame from the server"
        return exc.rcvd.code, exc.rcvd.reason, messages


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def start_stream(url: str, key: str, rec, **start):
    ws = connect(ws_url(url), additional_headers=bearer(key), max_size=None).__enter__()
    ws.send(json.dumps({"type": "start", "fps": rec.fps, "camera": rec.camera.to_dict(), **start}))
    started = recv(ws)
    assert started["type"] == "started", started
    return ws


def frame_msg(n, w, v, seq=0) -> str:
    return json.dumps(
        {
            "type": "frame",
            "seq": seq,
            "normalized": np.asarray(n)[:, :2].tolist(),
            "world": np.asarray(w).tolist(),
            "visibility": np.asarray(v).tolist(),
        }
    )


@pytest.fixture(scope="module")
def hard_server(tmp_path_factory):
    """``physiopose serve`` (one worker = one process) under a 3 GiB address-space limit, logging at info level."""
    tmp = tmp_path_factory.mktemp("hard")
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b")}
    srv = ServerProcess(
        db_url,
        env={
            "PHYSIOPOSE_MAX_FRAME_RATE": "5000",
            "PHYSIOPOSE_HEADER_TIMEOUT_S": "1",
            "PHYSIOPOSE_AUTH_FAILURES_PER_MINUTE": "1000",
        },
        log_path=tmp / "server.log",
        log_level="info",
        memory_limit=3 * 1024 * MiB,
    ).start()
    srv.keys = keys
    srv.tmp = tmp
    try:
        yield srv
    finally:
        srv.stop()


# --- 1. one request must not take the server's memory ------------------------------------------------------------
@pytest.mark.parametrize("unit", [b"0,", b"[],", b'{"time_s":0},'], ids=["zeros", "empty-lists", "tiny-frames"])
def test_a_50_mb_json_body_is_refused_in_bounded_memory(hard_server, unit):
    """Before: (T, 33, 3) arrays for T = len(list) were allocated before the items were checked (anon-rss 23 GB)."""
    body = b"[" + unit * (50 * MiB // len(unit)) + b"0]"
    before = hard_server.peak_rss()
    r = httpx.post(
        hard_server.url + "/v1/refine?fps=30",
        content=body,
        timeout=120,
        headers={**bearer(hard_server.keys["A"]), "Content-Type": "application/json"},
    )
    # refused for its size before parsing (under the address-space limit the old code failed its allocation: 422)
    assert r.status_code == 413 and "to parse" in r.json()["detail"], r.text
    grown = hard_server.peak_rss() - before
    assert grown < 400 * MiB, f"the server's peak RSS grew by {grown / MiB:.0f} MiB"
    assert httpx.get(hard_server.url + "/healthz").status_code == 200


def test_a_csv_with_too_many_frames_is_refused_before_its_arrays(tmp_path, svc_recording):
    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'f.sqlite3'}"
    key = make_key(db_url, "t")
    path = pio.write_landmarks(
        tmp_path / "long.csv",
        pio.LandmarkSequence(
            time_s=np.arange(60) / 30.0,
            normalized=rec.normalized[:60],
            world=rec.world[:60],
            visibility=rec.visibility[:60],
            fps=30.0,
        ),
    )
    with ThreadServer(db_url, warmup=False, max_refine_frames=50) as srv:
        r = httpx.post(
            srv.url + "/v1/refine",
            content=path.read_bytes(),
            timeout=60,
            headers={**bearer(key), "Content-Type": "text/csv"},
        )
        assert r.status_code == 413 and "50" in r.json()["detail"], r.text


def test_landmark_readers_check_limits_before_allocating(tmp_path, svc_recording):
    rec = svc_recording
    seq = pio.LandmarkSequence(
        time_s=np.arange(20) / 30.0,
        normalized=rec.normalized[:20],
        world=rec.world[:20],
        visibility=rec.visibility[:20],
        fps=30.0,
    )
    for suffix in (".json", ".csv", ".parquet"):
        path = pio.write_landmarks(tmp_path / f"r{suffix}", seq)
        assert pio.read_landmarks(path, max_frames=20).n_frames == 20
        with pytest.raises(pio.LandmarkLimitError):
            pio.read_landmarks(path, max_frames=19)
    # items that are not frames are refused before anything is allocated per item
    bad = tmp_path / "zeros.json"
    bad.write_text("[" + "0," * 1000 + "0]")
    with pytest.raises(ValueError, match="frame 0 must be an object"):
        pio.read_landmarks(bad)
    # a Parquet whose strings decompress to far more than a landmark table holds (a compression bomb)
    import pyarrow as pa
    import pyarrow.parquet as pq

    df = seq.to_frame()
    df["name"] = ["x" * 20_000 + str(i) for i in range(len(df))]  # distinct: no dictionary encoding
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), tmp_path / "bomb.parquet", compression="zstd")
    assert (tmp_path / "bomb.parquet").stat().st_size < 2 * MiB
    with pytest.raises(pio.LandmarkLimitError, match="uncompressed"):
        pio.read_landmarks(tmp_path / "bomb.parquet", max_frames=1000)


def test_large_uploads_are_refined_in_a_child_process(tmp_path, svc_recording):
    """In the worker, the parsers and a long refinement hold the interpreter lock its streams need: large jobs run
    in a child process, with the same results and the same errors."""
    # job files this test's jobs might leave behind (not those of earlier, interrupted runs on this machine)
    leftovers = lambda: set(Path(tempfile.gettempdir()).glob("physiopose-upload-*/job.pickle"))  # noqa: E731
    before = leftovers()
    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'child.sqlite3'}"
    key = make_key(db_url, "t")
    seq = pio.LandmarkSequence(
        time_s=np.arange(150) / 30.0, normalized=rec.normalized, world=rec.world, visibility=rec.visibility, fps=30.0
    )
    cam = rec.camera
    q = f"fps=30.0&width={cam.width}&height={cam.height}&fx={cam.fx!r}&fy={cam.fy!r}&cx={cam.cx!r}&cy={cam.cy!r}"
    local = physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, 30.0, rec.camera)
    with ThreadServer(db_url, warmup=False, refine_in_child_bytes=1, max_refine_frames=200) as srv:
        for suffix, ctype in ((".json", "application/json"), (".parquet", "application/vnd.apache.parquet")):
            path = pio.write_landmarks(tmp_path / f"up{suffix}", seq)
            r = httpx.post(
                f"{srv.url}/v1/refine?{q}&participant_id=kid{suffix}",
                content=path.read_bytes(),
                headers={**bearer(key), "Content-Type": ctype},
                timeout=120,
            )
            assert r.status_code == 200, r.text
            body = r.json()
            np.testing.assert_allclose(np.array(body["world"], dtype=float), local.world, rtol=0, atol=1e-12)
            assert body["stored"] is True and body["bone_ratios"] == local.bone_ratios.to_dict()
        # the child's errors are the worker's: too many frames, a degenerate frame
        with ThreadServer(db_url, warmup=False, refine_in_child_bytes=1, max_refine_frames=100) as small:
            r = httpx.post(
                small.url + "/v1/refine",
                content=path.read_bytes(),
                timeout=120,
                headers={**bearer(key), "Content-Type": "application/vnd.apache.parquet"},
            )
            assert r.status_code == 413, r.text
        world = rec.world.copy()
        world[3] = 0.0
        bad = pio.write_landmarks(
            tmp_path / "bad.parquet",
            pio.LandmarkSequence(
                time_s=seq.time_s, normalized=rec.normalized, world=world, visibility=rec.visibility, fps=30.0
            ),
        )
        r = httpx.post(
            srv.url + "/v1/refine",
            content=bad.read_bytes(),
            timeout=120,
            headers={**bearer(key), "Content-Type": "application/vnd.apache.parquet"},
        )
        assert r.status_code == 422 and "degenerate" in r.json()["detail"], r.text
    assert not leftovers() - before


def test_the_json_parse_estimate_bounds_what_parsing_takes(tmp_path, svc_recording):
    """The estimate is above what json.loads allocates for the worst token mixes, and within 10x for real files."""
    from physiopose.service.uploads import json_parse_estimate

    rec = svc_recording
    real = pio.write_landmarks_json(
        tmp_path / "real.json",
        pio.LandmarkSequence(
            time_s=np.arange(150) / 30.0,
            normalized=rec.normalized,
            world=rec.world,
            visibility=rec.visibility,
            fps=30.0,
        ),
    )
    size = real.stat().st_size
    assert json_parse_estimate(real) < 10 * size
    script = (
        "import json,resource,sys; t=open(sys.argv[1]).read(); b=resource.getrusage(0).ru_maxrss; "
        "d=json.loads(t); print((resource.getrusage(0).ru_maxrss-b)*1024)"
    )
    for name, unit in (
        ("lists", b"[],"),
        ("dicts", b"{},"),
        ("strings", b'"ab",'),
        ("floats", b"0.5,"),
        ("entries", b'{"a":1.5,"b":2.5},'),
        ("nested", b"[[[]]],"),
    ):
        path = tmp_path / f"{name}.json"
        path.write_bytes(b"[" + unit * (8 * MiB // len(unit)) + b"0]")
        took = int(
            subprocess.run([sys.executable, "-c", script, str(path)], capture_output=True, text=True, check=True).stdout
        )
        # the estimate also counts the text twice (bytes + str), which the measurement excludes
        assert json_parse_estimate(path) > took, name


def test_other_bodies_are_capped_before_they_are_read(hard_server):
    """FastAPI parses a JSON body before authentication: without a cap anybody could make it parse gigabytes."""
    big = b'{"bone_ratios": [' + b"[]," * (2 * MiB) + b"[]]}"
    r = httpx.put(hard_server.url + "/v1/participants/p1", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "exceeds" in r.json()["detail"]

    def chunks():  # no Content-Length: counted as it arrives
        for i in range(0, len(big), 64 * 1024):
            yield big[i : i + 64 * 1024]

    r = httpx.put(
        hard_server.url + "/v1/participants/p1",
        content=chunks(),
        headers={**bearer(hard_server.keys["A"]), "Content-Type": "application/json"},
    )
    assert r.status_code == 413, r.text
    assert httpx.get(hard_server.url + "/healthz").status_code == 200


# --- 2. a batch refine must not stall streams ------------------------------------------------------------------
def test_batch_response_is_encoded_off_the_event_loop_in_small_pieces(tmp_path, svc_recording, monkeypatch):
    """Before: the whole response (41 MB for 30,001 frames) was built and json-encoded on the event loop. Now the
    refine thread appends it to the job's response files a chunk of at most 256 frames at a time (issue 22)."""
    from physiopose.service import response

    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'enc.sqlite3'}"
    key = make_key(db_url, "t")
    threads, chunks = [], []
    real_add = response.ResponseSpool.add

    def spy(self, chunk):
        threads.append(threading.current_thread().name)
        chunks.append(len(chunk["cost"]))
        return real_add(self, chunk)

    monkeypatch.setattr(response.ResponseSpool, "add", spy)
    n = 600
    normalized = np.concatenate([rec.normalized] * 4)[:n]
    world = np.concatenate([rec.world] * 4)[:n]
    visibility = np.concatenate([rec.visibility] * 4)[:n]
    with ThreadServer(db_url, warmup=False, refine_in_child_bytes=0) as srv, Client(srv.url, key) as c:
        remote = c.refine_sequence(normalized, world, visibility, rec.fps, rec.camera)
    local = physiopose.refine_sequence(normalized, world, visibility, rec.fps, rec.camera)
    np.testing.assert_allclose(remote.world, local.world, rtol=0, atol=1e-12, equal_nan=True)
    assert threads and all(t.startswith("physiopose-refine") for t in threads), threads
    assert sum(chunks) == n and max(chunks) <= 256, chunks  # 256 frames of 33 x 3 coordinates per orjson call


# --- 3. unauthenticated CPU: cheap hashes, failed attempts limited per address ---------------------------------
def test_keys_use_hmac_and_bogus_keys_cost_no_scrypt(tmp_path, monkeypatch):
    db_url = f"sqlite:///{tmp_path / 'k.sqlite3'}"
    key = make_key(db_url, "t")
    calls = []
    real_scrypt = auth_mod.hashlib.scrypt
    monkeypatch.setattr(auth_mod.hashlib, "scrypt", lambda *a, **k: calls.append(1) or real_scrypt(*a, **k))
    storage = Storage(db_url)
    try:
        a = auth_mod.Authenticator(storage)
        key_id, _secret = parse_key(key)
        assert storage.find_key(key_id)[0].startswith("hmac-sha256$")
        assert a.verify(key) is not None
        for bogus in (f"ppk_{key_id}_" + "A" * 43, "ppk_000000000000_" + "B" * 43):
            assert a.verify(bogus) is None
        assert calls == []
    finally:
        storage.close()


def test_a_legacy_scrypt_key_still_works_and_is_rehashed(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'legacy.sqlite3'}"
    make_key(db_url, "t")  # creates the schema
    full, key_id, secret = auth_mod.generate_key()
    storage = Storage(db_url)
    try:
        storage.add_api_key("legacy", key_id, hash_secret_scrypt(secret))
        assert auth_mod.Authenticator(storage).verify(f"ppk_{key_id}_" + "C" * 43) is None
        assert storage.find_key(key_id)[0].startswith("scrypt$")  # a failed attempt changes nothing
        assert auth_mod.Authenticator(storage).verify(full).tenant == "legacy"
        stored = storage.find_key(key_id)[0]
        assert stored.startswith("hmac-sha256$") and auth_mod.verify_secret(secret, stored)
        assert auth_mod.Authenticator(storage).verify(full).tenant == "legacy"
    finally:
        storage.close()


def test_failed_authentications_are_limited_per_address(tmp_path, svc_recording):
    db_url = f"sqlite:///{tmp_path / 'rl.sqlite3'}"
    key = make_key(db_url, "t")
    bogus = key[: key.rindex("_") + 1] + "Z" * 43
    clock = FakeClock()  # the window moves only when the test says so
    with ThreadServer(db_url, warmup=False, auth_failures_per_minute=5, clock=clock) as srv:
        assert httpx.get(srv.url + "/v1/participants", headers=bearer(key)).status_code == 200
        codes = [httpx.get(srv.url + "/v1/participants", headers=bearer(bogus)).status_code for _ in range(6)]
        assert codes == [401] * 5 + [429], codes
        r = httpx.get(srv.url + "/v1/participants", headers=bearer(bogus))
        assert r.status_code == 429 and r.headers["retry-after"] == "60"  # the first failure leaves in 60 s
        assert r.json()["detail"].startswith("too many failed authentications")
        with connect(ws_url(srv.url), additional_headers=bearer(bogus)) as ws:
            code, reason, _ = expect_close(ws)
        assert code == 1008 and "too_many_auth_failures" in reason and "retry in 60 s" in reason
        # a key this worker has verified keeps working from the same address
        assert httpx.get(srv.url + "/v1/participants", headers=bearer(key)).status_code == 200
        start_stream(srv.url, key, svc_recording).close()
        # a minute later the failures have left the window: the address may try again
        clock.advance(60.0)
        assert httpx.get(srv.url + "/v1/participants", headers=bearer(bogus)).status_code == 401


# --- 4. keys in the log ----------------------------------------------------------------------------------------
def test_api_keys_never_reach_the_log(hard_server, svc_recording):
    key = hard_server.keys["A"]
    _, secret = parse_key(key)
    with connect(ws_url(hard_server.url) + "?api_key=" + key) as ws:
        ws.send(json.dumps({"type": "start", "fps": 30}))
        assert recv(ws)["type"] == "started"
        ws.send(json.dumps({"type": "end"}))
        expect_close(ws)
    assert httpx.get(hard_server.url + "/v1/participants?api_key=" + key, headers=bearer(key)).status_code == 200
    marker = "log-marker-" + os.urandom(4).hex()
    httpx.get(hard_server.url + "/healthz?" + marker)
    log_path = hard_server.tmp / "server.log"

    def logged() -> str:
        return log_path.read_text()

    import time

    deadline = time.monotonic() + 20  # access-log lines are written after the responses; wait for the last one
    while marker not in logged() and time.monotonic() < deadline:
        time.sleep(0.05)
    text = logged()
    assert marker in text
    assert "/v1/stream?api_key=" in text and "/v1/participants?api_key=" in text  # the lines are there ...
    assert secret not in text and key not in text  # ... without the key
    assert "api_key=***" in text


# --- 5. degenerate frames through the service -----------------------------------------------------------------
def test_degenerate_frames_are_rejected_not_crashing(hard_server, svc_recording):
    """Before: ZeroDivisionError in the solver, WebSocket close 1011 and REST 500."""
    rec = svc_recording
    key = hard_server.keys["A"]
    zeros = np.zeros((33, 3))
    bone = rec.world[0].copy(), rec.normalized[0].copy()
    bone[0][15], bone[1][15] = bone[0][13], bone[1][13]
    ws = start_stream(hard_server.url, key, rec)
    for n, w in (
        (zeros, zeros),
        (np.full((33, 3), 0.5), np.full((33, 3), 0.1)),
        (np.full((33, 3), 1e-300), np.full((33, 3), 1e-300)),
        (bone[1], bone[0]),
    ):
        ws.send(frame_msg(n, w, np.ones(33)))
        reply = recv(ws)
        assert reply["type"] == "error" and reply["code"] == "invalid_frame" and not reply["fatal"], reply
        assert "degenerate" in reply["message"]
    ws.send(frame_msg(rec.normalized[0], rec.world[0], rec.visibility[0]))
    assert recv(ws)["type"] == "result"
    ws.close()
    seq = pio.LandmarkSequence(
        time_s=np.arange(3) / 30.0,
        normalized=np.stack([np.zeros((33, 3))] * 3),
        world=np.stack([zeros] * 3),
        visibility=np.ones((3, 33)),
        fps=30.0,
    )
    buf = io.BytesIO()
    path = pio.write_landmarks_json(hard_server.tmp / "zeros.json", seq)
    buf.write(path.read_bytes())
    r = httpx.post(
        hard_server.url + "/v1/refine?fps=30&width=640&height=480",
        content=buf.getvalue(),
        headers={**bearer(key), "Content-Type": "application/json"},
        timeout=60,
    )
    assert r.status_code == 422 and "degenerate" in r.json()["detail"], r.text


# --- 6. 422 where 422 belongs ---------------------------------------------------------------------------------
def _state(**n_updates) -> dict:
    st = physiopose.BoneRatioState.initial().to_dict()
    st["n_updates"] = {k: n_updates.get(k, v) for k, v in st["n_updates"].items()}
    return st


@pytest.mark.parametrize(
    "body",
    [
        json.dumps({"bone_ratios": physiopose.BoneRatioState.initial().to_dict()}).replace("0.0862", "NaN", 1),
        json.dumps({"bone_ratios": physiopose.BoneRatioState.initial().to_dict()}).replace("0.0862", "Infinity", 1),
        json.dumps({"bone_ratios": _state(ulna=2**70)}),
        json.dumps({"bone_ratios": _state(ulna=2**63 - 5)}),
        json.dumps({"bone_ratios": "no"}),
    ],
    ids=["nan", "infinity", "n_updates-2**70", "n_updates-near-2**63", "wrong-type"],
)
def test_bad_participant_states_get_a_one_line_422(hard_server, body):
    r = httpx.put(
        hard_server.url + "/v1/participants/p-422",
        content=body,
        headers={**bearer(hard_server.keys["A"]), "Content-Type": "application/json"},
    )
    assert r.status_code == 422, (r.status_code, r.text)
    detail = r.json()["detail"]
    assert isinstance(detail, str) and "\n" not in detail and "bone_ratios" in detail
    assert (
        httpx.get(hard_server.url + "/v1/participants/p-422", headers=bearer(hard_server.keys["A"])).status_code == 404
    )


def test_query_errors_are_one_line_too(hard_server):
    r = httpx.post(
        hard_server.url + "/v1/refine?fps=-3",
        content=b"[]",
        headers={**bearer(hard_server.keys["A"]), "Content-Type": "application/json"},
    )
    assert r.status_code == 422 and isinstance(r.json()["detail"], str) and "fps" in r.json()["detail"]


def test_a_start_with_a_huge_n_updates_is_an_invalid_start(hard_server, svc_recording):
    rec = svc_recording
    with connect(ws_url(hard_server.url), additional_headers=bearer(hard_server.keys["A"])) as ws:
        ws.send(json.dumps({"type": "start", "fps": 30, "bone_ratios": _state(femur=2**70)}))
        reply = recv(ws)
        assert reply["type"] == "error" and reply["code"] == "invalid_start" and not reply["fatal"], reply
        ws.send(json.dumps({"type": "start", "fps": 30, "camera": rec.camera.to_dict()}))
        assert recv(ws)["type"] == "started"


def test_uploaded_coordinates_have_the_websockets_limits(hard_server, svc_recording):
    rec = svc_recording
    world = rec.world[:10].copy()
    world[4, 7, 1] = 1e300
    seq = pio.LandmarkSequence(
        time_s=np.arange(10) / 30.0,
        normalized=rec.normalized[:10],
        world=world,
        visibility=rec.visibility[:10],
        fps=30.0,
    )
    path = pio.write_landmarks_json(hard_server.tmp / "far.json", seq)
    r = httpx.post(
        hard_server.url + "/v1/refine",
        content=path.read_bytes(),
        headers={**bearer(hard_server.keys["A"]), "Content-Type": "application/json"},
        timeout=60,
    )
    assert r.status_code == 422 and "frame 4 landmark 7" in r.json()["detail"], r.text


# --- 7. the smaller ones ---------------------------------------------------------------------------------------
def open_stream_workers(db_url: str) -> list[int]:
    """``worker_pid`` of every row of ``active_streams`` (the streams the per-key limit counts)."""
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            return sorted(conn.execute(text("SELECT worker_pid FROM active_streams")).scalars())
    finally:
        engine.dispose()


def test_a_crashed_servers_streams_do_not_lock_the_key_out(tmp_path, db_url, svc_recording):
    """Before: the dead worker's stream rows counted against the key for stream_stale_s (45 s). Now a worker that
    starts forgets the rows of this host's dead workers: the key's slot is free at once, not when the row is stale."""
    rec = svc_recording
    key = make_key(db_url, "t")
    # a row goes stale only after an hour here: the slot can only come free by the dead worker's row being dropped
    env = {"PHYSIOPOSE_MAX_STREAMS_PER_KEY": "1", "PHYSIOPOSE_STREAM_STALE_S": "3600"}
    srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
    try:
        ws = start_stream(srv.url, key, rec)
        dead = int(ws.response.headers[WORKER_HEADER])
        with connect(ws_url(srv.url), additional_headers=bearer(key)) as second:  # the key's one slot is taken
            code, reason, _ = expect_close(second)
        assert code == 1008 and "too_many_streams" in reason
        srv.kill()  # SIGKILL: the stream's row is never deleted by its worker
        ws.close()
        assert open_stream_workers(db_url) == [dead]
        srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
        ws = start_stream(srv.url, key, rec)  # the key's slot is free again
        alive = int(ws.response.headers[WORKER_HEADER])
        assert alive != dead and open_stream_workers(db_url) == [alive]  # the dead worker's row is gone
        ws.close()
    finally:
        srv.stop()


def heartbeat_round(clock: FakeClock) -> None:
    """Run the in-process server's next heartbeat round: once it sleeps on ``clock``, advance it by the period."""
    wait_for(lambda: clock.pending("sleep"), what="the heartbeat's sleep")
    clock.advance(ServiceSettings().stream_heartbeat_s)


def test_revoking_or_deleting_ends_open_streams(db_url, svc_recording):
    rec = svc_recording
    key = make_key(db_url, "t")
    other = make_key(db_url, "doomed")
    clock = FakeClock()  # the heartbeat (every 10 s) runs when the test advances the server's clock
    with ThreadServer(db_url, warmup=False, clock=clock) as srv:
        ws = start_stream(srv.url, key, rec)
        ws_other = start_stream(srv.url, other, rec, participant_id="p1")
        storage = Storage(db_url)
        try:
            assert storage.revoke_key(parse_key(key)[0])
        finally:
            storage.close()
        heartbeat_round(clock)
        code, reason, messages = expect_close(ws)
        assert code == 1008 and "key_revoked" in reason and messages[-1]["fatal"]
        assert httpx.get(srv.url + "/v1/participants", headers=bearer(key)).status_code == 401  # forgotten, 20 s early
        # deleting a tenant: its keys, participants and streams go
        out = subprocess.run(
            [sys.executable, "-m", "physiopose.service", "tenants", "delete", "doomed", "--yes", "--db", db_url],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        )
        assert "deleted tenant doomed" in out.stdout
        heartbeat_round(clock)
        code, reason, _ = expect_close(ws_other)
        assert code == 1008 and "key_revoked" in reason
        assert httpx.get(srv.url + "/v1/participants", headers=bearer(other)).status_code == 401
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("SELECT COUNT(*) FROM tenants WHERE name = 'doomed'")).scalar_one() == 0
            assert conn.execute(text("SELECT COUNT(*) FROM participants")).scalar_one() == 0
    finally:
        engine.dispose()
    listed = subprocess.run(
        [sys.executable, "-m", "physiopose.service", "tenants", "list", "--db", db_url],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert "doomed" not in listed and listed.startswith("t\t")


def test_slow_headers_are_cut_off(hard_server):
    """Before: uvicorn waited for headers forever (100 slowloris sockets stayed open 71 s)."""
    socks = []
    for _ in range(20):
        s = socket.create_connection(("127.0.0.1", hard_server.port))
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never the final blank line
        s.settimeout(30)
        socks.append(s)
    for s in socks:
        assert s.recv(1024) == b""  # closed by the server (after its 1 s deadline), not by our 30 s timeout
        s.close()
    assert httpx.get(hard_server.url + "/healthz").status_code == 200


def test_a_slow_upload_cannot_hold_a_refine_slot(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'slow.sqlite3'}"
    key = make_key(db_url, "t")
    with ThreadServer(db_url, warmup=False, body_timeout_s=1.0) as srv:
        with socket.create_connection(("127.0.0.1", srv.port)) as s:
            s.sendall(
                f"POST /v1/refine HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\n"
                "Content-Type: application/json\r\nContent-Length: 100000\r\n\r\n[{".encode()
            )
            s.settimeout(30)
            assert s.recv(4096).startswith(b"HTTP/1.1 408")
        assert httpx.get(srv.url + "/healthz").status_code == 200


def test_security_headers(hard_server):
    r = httpx.get(hard_server.url + "/v1/participants", headers=bearer(hard_server.keys["A"]))
    assert r.headers["x-content-type-options"] == "nosniff" and r.headers["cache-control"] == "no-store"
    r = httpx.get(hard_server.url + "/v1/participants")
    assert r.status_code == 401 and r.headers["cache-control"] == "no-store"
    r = httpx.get(hard_server.url + "/healthz")
    assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"


def test_docs_can_be_switched_off(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'docs.sqlite3'}"
    with ThreadServer(db_url, warmup=False, docs=False) as srv:
        assert httpx.get(srv.url + "/docs").status_code == 404
        assert httpx.get(srv.url + "/openapi.json").status_code == 200


def test_the_sqlite_file_is_private(tmp_path):
    path = tmp_path / "new" / "db.sqlite3"
    engine = make_engine(f"sqlite:///{path}")
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE t (x INTEGER)")
        conn.exec_driver_sql("INSERT INTO t VALUES (1)")
        for suffix in ("", "-wal", "-shm"):
            p = path.with_name(path.name + suffix)
            assert stat.S_IMODE(p.stat().st_mode) == 0o600, (suffix, oct(p.stat().st_mode))
    engine.dispose()
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
