"""Issue 22: the service under a hostile tenant (and a hostile stranger).

One test (or a group) per finding, each failing on the service as it was before the fixes: unbounded request
headers, a quadratic column check, 500/1011 on valid-looking numbers, a tenant's flood and admission of new
streams, the racy failed-authentication limit, and the clean-ups (a deleted tenant's stores, upload spools after a
crash). Real servers: a ``physiopose serve`` subprocess
for memory, in-process uvicorn servers where a test needs a setting small.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import urllib.parse

import httpx
import numpy as np
import pytest
from service_helpers import ServerProcess, make_key
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

MiB = 1024 * 1024


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def ws_url(url: str) -> str:
    return url.replace("http://", "ws://") + "/v1/stream"


def recv(ws) -> dict:
    return json.loads(ws.recv(timeout=30))


def expect_close(ws) -> tuple[int, str, list]:
    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=30)))
    except ConnectionClosed as exc:
        assert exc.rcvd is not None, "no close frame from the server"
        return exc.rcvd.code, exc.rcvd.reason, messages


@pytest.fixture(scope="module")
def hostile_server(tmp_path_factory):
    """``physiopose serve`` (one worker = one process) with two tenants' keys, logging at info level."""
    tmp = tmp_path_factory.mktemp("hostile")
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b")}
    srv = ServerProcess(
        db_url,
        env={
            "PHYSIOPOSE_MAX_FRAME_RATE": "5000",
            "PHYSIOPOSE_HEADER_TIMEOUT_S": "5",
            "PHYSIOPOSE_AUTH_FAILURES_PER_MINUTE": "1000",
        },
        log_path=tmp / "server.log",
        log_level="info",
    ).start()
    srv.keys = keys
    srv.tmp = tmp
    try:
        yield srv
    finally:
        srv.stop()


# --- 1. request heads are bounded ------------------------------------------------------------------------------
def _send_endless_headers(port: int, megabytes: int, answers: list) -> None:
    """``GET /healthz`` and then ``megabytes`` MiB of 8,000-byte header lines, never ending the headers; appends
    what the server answered (b"" if it just closed)."""
    s = socket.create_connection(("127.0.0.1", port))
    try:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        line = b"X-Filler: " + b"a" * 7988 + b"\r\n"
        try:
            for _ in range(megabytes * MiB // len(line)):
                s.sendall(line)
        except OSError:  # the server refused and closed: its answer is already in our receive buffer
            pass
        s.settimeout(30)
        try:
            answers.append(s.recv(4096))
        except OSError:
            answers.append(b"")
    finally:
        s.close()


def test_endless_request_headers_get_431_in_bounded_memory(hostile_server):
    """Before: 16 connections each sending 8,000 header lines of 8,000 bytes were all buffered (1 GiB in 3.6 s,
    server RSS 940 -> 1,972 MiB); no answer until the header deadline closed them."""
    before = hostile_server.peak_rss()
    answers: list[bytes] = []
    threads = [
        threading.Thread(target=_send_endless_headers, args=(hostile_server.port, 4, answers)) for _ in range(16)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(answers) == 16
    for answer in answers:
        assert answer.startswith(b"HTTP/1.1 431 "), answer[:200]
        head, _, body = answer.partition(b"\r\n\r\n")
        assert b"x-content-type-options: nosniff" in head
        assert json.loads(body) == {"detail": "request headers exceed 32768 bytes"}
    grown = hostile_server.peak_rss() - before
    assert grown < 48 * MiB, f"the server's peak RSS grew by {grown / MiB:.0f} MiB for 64 MiB of headers"
    assert httpx.get(hostile_server.url + "/healthz").status_code == 200


def test_ordinary_requests_and_bodies_pass_the_header_bound(hostile_server):
    """The bound counts the head only: a body larger than it, arriving with the head, is not refused for it."""
    key = hostile_server.keys["A"]
    r = httpx.put(
        hostile_server.url + "/v1/participants/p01",
        content=json.dumps({"bone_ratios": {"ratios": {}, "std": {}}, "pad": "x" * 100_000}),
        headers={**bearer(key), "Content-Type": "application/json", "X-Long": "v" * 20_000},
    )
    assert r.status_code == 422 and "extra" in r.json()["detail"].lower(), r.text
    with httpx.Client() as c:  # a kept-alive connection: every request's head is counted from zero
        for _ in range(5):
            assert c.get(hostile_server.url + "/healthz", headers={"X-Long": "v" * 20_000}).status_code == 200


# --- 2. linear parsers, bounded messages --------------------------------------------------------------------------
@pytest.mark.parametrize("n_columns", [3_000, 100_000])
def test_a_wide_csv_upload_is_a_short_422(hostile_server, n_columns):
    """Before: 100,000 column names (690 kB) held the worker's refine slot for ~5 minutes in a quadratic check; at
    3,000 columns the 422 echoed every name (26 kB for a 17 kB upload). The server keeps answering meanwhile."""
    body = (",".join(f"c{i}" for i in range(n_columns)) + "\n" + ",".join(["1"] * n_columns) + "\n").encode()
    r = httpx.post(
        hostile_server.url + "/v1/refine?fps=30",
        content=body,
        headers={**bearer(hostile_server.keys["A"]), "Content-Type": "text/csv"},
        timeout=120,
    )
    assert r.status_code == 422 and len(r.content) < 400, r.content[:500]
    assert "a landmark table" in r.json()["detail"]


# --- 4. numbers at the edge: 4xx / an error message, never a 500 or a 1011 --------------------------------------
@pytest.fixture(scope="module")
def small_json(svc_recording) -> bytes:
    """Ten frames of landmark JSON (``physiopose.io``'s format), for ``POST /v1/refine``."""
    from physiopose import io as pio

    rec = svc_recording
    seq = pio.LandmarkSequence(
        time_s=np.arange(10) / 30.0,
        normalized=rec.normalized[:10],
        world=rec.world[:10],
        visibility=rec.visibility[:10],
        fps=30.0,
    )
    return pio.encode_landmarks_json(seq).encode()


@pytest.mark.parametrize(
    "camera",
    [
        "fx=1e-300&fy=1e-300&cx=640&cy=360",
        "fx=1108&fy=1108&cx=1e308&cy=360",
        "fx=1108&fy=1e-300&cx=640&cy=360",
        "fx=1e300&fy=1108&cx=640&cy=360",
    ],
    ids=["tiny-focal", "huge-cx", "tiny-fy", "huge-fx"],
)
def test_absurd_intrinsics_in_a_refine_query_are_a_422(hostile_server, small_json, camera):
    """Before: 500, ZeroDivisionError in pipeline.sequence_steps (and a 500 without the security headers)."""
    r = httpx.post(
        f"{hostile_server.url}/v1/refine?fps=30&width=1280&height=720&{camera}",
        content=small_json,
        headers={**bearer(hostile_server.keys["A"]), "Content-Type": "application/json"},
        timeout=120,
    )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail.startswith("camera: ") and ("focal length" in detail or "outside the image" in detail), detail
    assert "\n" not in detail and len(detail) <= 300


def test_absurd_intrinsics_in_a_stream_start_are_an_invalid_start(hostile_server, svc_recording):
    """Before: the start was accepted and the first frame closed the stream with 1011."""
    rec = svc_recording
    with connect(ws_url(hostile_server.url), additional_headers=bearer(hostile_server.keys["A"])) as ws:
        ws.send(
            json.dumps(
                {
                    "type": "start",
                    "fps": 30.0,
                    "camera": {"width": 1280, "height": 720, "fx": 1e-300, "fy": 1e-300, "cx": 640.0, "cy": 360.0},
                }
            )
        )
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == "invalid_start" and not err["fatal"], err
        assert err["message"].startswith("camera: fx=1e-300 px is no focal length"), err
        ws.send(json.dumps({"type": "start", "fps": 30.0, "camera": rec.camera.to_dict()}))  # the stream goes on
        assert recv(ws)["type"] == "started"


def _frame(rec, t: int, **extra) -> str:
    return json.dumps(
        {
            "type": "frame",
            "normalized": rec.normalized[t][:, :2].tolist(),
            "world": rec.world[t].tolist(),
            "visibility": rec.visibility[t].tolist(),
            **extra,
        }
    )


@pytest.mark.parametrize("seq", [2**64, 2**53 + 1, -1, 10**400], ids=["2**64", "2**53+1", "negative", "10**400"])
def test_an_out_of_range_seq_is_rejected_and_not_echoed(hostile_server, svc_recording, seq):
    """Before: ``"seq": 18446744073709551616`` closed the stream with 1011 (the error reply echoing it could not be
    encoded: Integer exceeds 64-bit range)."""
    rec = svc_recording
    with connect(ws_url(hostile_server.url), additional_headers=bearer(hostile_server.keys["A"])) as ws:
        ws.send(json.dumps({"type": "start", "fps": 30.0, "camera": rec.camera.to_dict()}))
        assert recv(ws)["type"] == "started"
        ws.send(_frame(rec, 0).replace('"type": "frame"', f'"type": "frame", "seq": {seq}'))
        err = recv(ws)
        assert err["type"] == "error" and err["code"] == "invalid_frame" and err["seq"] is None, err
        assert err["message"].startswith("seq: "), err
        ws.send(_frame(rec, 0, seq=2**53))  # the largest accepted seq is echoed
        res = recv(ws)
        assert res["type"] == "result" and res["seq"] == 2**53, res


def _state(**ratios) -> dict:
    import physiopose

    d = physiopose.BoneRatioState.initial().to_dict()
    d["ratios"].update(ratios)
    return d


@pytest.mark.parametrize(
    ("state", "message"),
    [
        (
            {**_state(), "ratios": dict.fromkeys(_state()["ratios"], 1e-300)},
            "ratios.ulna=1e-300 is not a human proportion",
        ),
        (
            _state(femur=0.2, tibia=0.18),
            "the fixed bones' ratios (pelvis + both sides' ulna, humerus, femur, tibia) sum",
        ),
        (
            {**_state(), "std": dict.fromkeys(_state()["std"], 1e-300)},
            "std.ulna: Input should be greater than or equal",
        ),
    ],
    ids=["all-1e-300", "sum-not-1", "std-1e-300"],
)
def test_bone_ratios_must_be_a_human_state(hostile_server, svc_recording, state, message):
    """Before: ratios all 1e-300 were stored (200) and streams then reported ratios of about 0."""
    key = hostile_server.keys["A"]
    r = httpx.put(hostile_server.url + "/v1/participants/p-ratio", json={"bone_ratios": state}, headers=bearer(key))
    assert r.status_code == 422 and message in r.json()["detail"], r.text
    assert httpx.get(hostile_server.url + "/v1/participants/p-ratio", headers=bearer(key)).status_code == 404
    with connect(ws_url(hostile_server.url), additional_headers=bearer(key)) as ws:
        ws.send(
            json.dumps({"type": "start", "fps": 30.0, "camera": svc_recording.camera.to_dict(), "bone_ratios": state})
        )
        err = recv(ws)
        assert err["code"] == "invalid_start" and message in err["message"], err


def test_a_stored_state_passes_the_ratio_checks(hostile_server, svc_recording):
    """What the engine learns (ratios renormalised to sum 1) and what a client rounds to 4 digits are accepted."""
    import physiopose

    rec = svc_recording
    learnt = physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera).bone_ratios
    rounded = learnt.to_dict()
    rounded["ratios"] = {k: round(v, 4) for k, v in rounded["ratios"].items()}
    for i, state in enumerate((learnt.to_dict(), rounded)):
        r = httpx.put(
            f"{hostile_server.url}/v1/participants/p-learnt-{i}",
            json={"bone_ratios": state},
            headers=bearer(hostile_server.keys["A"]),
        )
        assert r.status_code == 201, r.text


@pytest.mark.parametrize("path", ["p01%0A", "p01%0D", "p01%00"])
def test_a_participant_id_with_a_control_character_is_refused(hostile_server, path):
    """Before: ``PUT /v1/participants/p01%0A`` stored ``"p01\\n"`` (``re.match`` lets "$" match before a newline)."""
    key = hostile_server.keys["A"]
    r = httpx.put(f"{hostile_server.url}/v1/participants/{path}", json={"bone_ratios": _state()}, headers=bearer(key))
    assert r.status_code == 422 and r.json()["detail"].startswith("participant id must be"), r.text
    listed = httpx.get(hostile_server.url + "/v1/participants", headers=bearer(key)).json()["participants"]
    assert urllib.parse.unquote(path) not in listed


def test_error_texts_are_one_bounded_line(hostile_server, svc_recording):
    """Keys and values of the input never come back whole: REST details and stream errors are one line of at most
    300 characters (a 60 kB unknown key used to be echoed in the location of the error)."""
    key = hostile_server.keys["A"]
    long_key = "k\n" * 20_000
    r = httpx.put(
        hostile_server.url + "/v1/participants/p02",
        json={"bone_ratios": {**_state(), long_key: 1}},
        headers=bearer(key),
    )
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "\n" not in detail and len(detail) <= 300, detail[:500]
    with connect(ws_url(hostile_server.url), additional_headers=bearer(key)) as ws:
        ws.send(json.dumps({"type": "start", "fps": 30.0, "camera": svc_recording.camera.to_dict()}))
        assert recv(ws)["type"] == "started"
        ws.send(
            _frame(svc_recording, 0).replace('"type": "frame"', json.dumps(long_key[:30_000]) + ': 1, "type": "frame"')
        )
        err = recv(ws)
        assert err["code"] == "invalid_frame" and "\n" not in err["message"] and len(err["message"]) <= 300, err


def test_an_unhandled_error_is_a_one_line_json_500_with_the_security_headers(tmp_path):
    """Before: Starlette's plain-text 500 went out without ``X-Content-Type-Options`` and the other headers."""
    from service_helpers import ThreadServer

    db_url = f"sqlite:///{tmp_path / 'boom.sqlite3'}"
    srv = ThreadServer(db_url, warmup=False)

    def boom() -> None:
        raise ZeroDivisionError("a bug")

    srv.app.add_api_route("/v1/boom", boom)
    with srv:
        r = httpx.get(srv.url + "/v1/boom")
    assert r.status_code == 500 and r.json() == {"detail": "internal server error"}
    assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"
    assert r.headers["cache-control"] == "no-store"


# --- 6. the failed-authentication limit cannot be raced ----------------------------------------------------------
class _SlowAuth:
    """An authenticator whose every verification fails, and waits until ``release`` is set (a slow database)."""

    def __init__(self):
        self.release = threading.Event()
        self.entered = 0
        self._lock = threading.Lock()

    def cached(self, key):
        return None

    def verify(self, key):
        with self._lock:
            self.entered += 1
        assert self.release.wait(60)
        return None


def test_concurrent_bogus_keys_cannot_pass_the_limit_together():
    """Before: the limit was checked, then the key verified, then the failure recorded: every attempt in flight
    passed the check (300 concurrent requests got 91 / 269 401s against a limit of 60)."""
    import asyncio

    from physiopose.service.auth import FailureLimiter
    from physiopose.service.context import AuthThrottled, ServiceContext
    from physiopose.service.settings import ServiceSettings

    auth = _SlowAuth()
    ctx = ServiceContext(ServiceSettings(), None, auth, failures=FailureLimiter(3))  # type: ignore[arg-type]

    async def attempt():
        try:
            return await ctx.authenticate("ppk_000000000000_" + "Z" * 43, "203.0.113.9")
        except AuthThrottled:
            return "throttled"

    async def main():
        tasks = [asyncio.create_task(attempt()) for _ in range(10)]
        while auth.entered + sum(t.done() for t in tasks) < 10:  # every attempt verifying or answered
            await asyncio.sleep(0.01)
        auth.release.set()
        return await asyncio.gather(*tasks)

    outcomes = asyncio.run(main())
    assert auth.entered == 3
    assert outcomes.count(None) == 3 and outcomes.count("throttled") == 7, outcomes


def test_failures_leave_the_window_and_successes_give_their_place_back():
    from physiopose.service.auth import FailureLimiter

    now = [1000.0]
    limiter = FailureLimiter(2, window_s=60.0, clock=lambda: now[0])
    assert limiter.reserve("a") is None
    limiter.release("a", failed=False)  # a success: not counted
    for _ in range(2):
        assert limiter.reserve("a") is None
        limiter.release("a", failed=True)
    now[0] += 10.0
    assert limiter.reserve("a") == pytest.approx(50.0)  # the first failure leaves the window in 50 s
    assert limiter.reserve("b") is None  # per address
    now[0] += 50.0
    assert limiter.reserve("a") is None


def test_a_burst_of_bogus_keys_on_a_real_server_gets_at_most_the_limit_of_401s(tmp_path):
    import asyncio

    from service_helpers import ThreadServer

    db_url = f"sqlite:///{tmp_path / 'race.sqlite3'}"
    key = make_key(db_url, "t")
    bogus = key[: key.rindex("_") + 1] + "Z" * 43

    async def burst(url: str) -> list[int]:
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=0)
        async with httpx.AsyncClient(limits=limits, timeout=60) as c:
            rs = await asyncio.gather(*(c.get(url + "/v1/participants", headers=bearer(bogus)) for _ in range(200)))
        return [r.status_code for r in rs]

    with ThreadServer(db_url, warmup=False, auth_failures_per_minute=30) as srv:
        codes = asyncio.run(burst(srv.url))
    assert codes.count(401) == 30 and codes.count(429) == 170, sorted(set(codes))


# --- 7. clean-ups ------------------------------------------------------------------------------------------------
def test_a_store_for_a_deleted_tenant_fails_at_once(db_url):
    """Before: every store of a deleted tenant's stream retried 200 times on the IntegrityError (``too many
    concurrent writers``), holding the worker's store thread for seconds while other tenants' stores waited."""
    from sqlalchemy import event

    import physiopose
    from physiopose.service.db import Storage

    make_key(db_url, "doomed")
    storage = Storage(db_url)
    try:
        tenant_id = storage.find_key(storage.list_keys("doomed")[0]["key_id"])[1].tenant_id
        state = physiopose.BoneRatioState.initial().to_dict()
        storage.store_learnt(tenant_id, "p01", state, 10, None, new_session=True)
        storage.delete_tenant("doomed")
        inserts = []
        event.listen(
            storage.engine,
            "before_cursor_execute",
            lambda conn, cursor, statement, *a: inserts.append(statement) if statement.startswith("INSERT") else None,
        )
        with pytest.raises(Exception) as err:
            storage.store_learnt(tenant_id, "p01", state, 20, None)
        assert type(err.value).__name__ == "TenantGone", repr(err.value)
        assert len(inserts) == 1, f"{len(inserts)} attempts"
    finally:
        storage.close()


def test_deleting_a_tenant_ends_its_streams_at_their_next_store(tmp_path, svc_recording):
    """The deleted tenant's stream closes with key_revoked at its next store (not after its heartbeat, set to
    10 minutes here), and another tenant's stream on the worker keeps storing."""
    from service_helpers import ThreadServer

    from physiopose.service.db import Storage

    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'gone.sqlite3'}"
    keys = {"A": make_key(db_url, "doomed"), "B": make_key(db_url, "other")}
    with ThreadServer(db_url, warmup=False, store_every=5, stream_heartbeat_s=600.0, max_frame_rate=5000.0) as srv:
        streams = {}
        for name in ("A", "B"):
            ws = connect(ws_url(srv.url), additional_headers=bearer(keys[name])).__enter__()
            ws.send(json.dumps({"type": "start", "fps": 30.0, "camera": rec.camera.to_dict(), "participant_id": "p"}))
            assert recv(ws)["type"] == "started"
            streams[name] = ws
        storage = Storage(db_url)
        try:
            assert storage.delete_tenant("doomed") is not None
        finally:
            storage.close()
        a = streams["A"]
        code = None
        for t in range(40):
            try:
                a.send(_frame(rec, t))
                reply = recv(a)
            except ConnectionClosed as exc:
                code, reason = exc.rcvd.code, exc.rcvd.reason
                break
            if reply["type"] == "error" and reply.get("fatal"):
                code, reason, _ = expect_close(a)
                break
        assert code == 1008 and reason.startswith("key_revoked"), (code, t)
        b = streams["B"]
        for t in range(10):
            b.send(_frame(rec, t))
            assert recv(b)["type"] == "result"
        b.send(json.dumps({"type": "end"}))
        ended = recv(b)
        assert ended["type"] == "ended" and ended["stored"], ended
        b.close()


def test_upload_folders_of_dead_workers_are_purged(tmp_path):
    """Folders named after a dead process, this process (a reused pid: it has no upload yet), or of the old naming
    and older than two hours go; a live worker's and a recent old-style one stay."""
    import os
    import subprocess
    import sys
    import time

    from physiopose.service.uploads import purge_stale_uploads

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        names = {
            "dead": f"physiopose-upload-{dead.pid}-abc",
            "mine": f"physiopose-upload-{os.getpid()}-def",
            "live": f"physiopose-upload-{live.pid}-ghi",
            "legacy-old": "physiopose-upload-k2j3h4",
            "legacy-new": "physiopose-upload-q8w7e6",
            "unrelated": "something-else",
        }
        for name in names.values():
            (tmp_path / name).mkdir()
            (tmp_path / name / "upload.json").write_text("[]")
        old = time.time() - 3 * 3600
        os.utime(tmp_path / names["legacy-old"], (old, old))
        assert purge_stale_uploads(str(tmp_path)) == 3
        left = {p.name for p in tmp_path.iterdir()}
        assert left == {names["live"], names["legacy-new"], names["unrelated"]}
    finally:
        live.kill()
        live.wait()


def test_a_killed_workers_upload_spool_is_removed_when_the_server_restarts(tmp_path):
    """Before: ``physiopose-upload-*`` folders of a crashed worker stayed in the temporary folder for good."""
    spool = tmp_path / "tmp"
    spool.mkdir()
    db_url = f"sqlite:///{tmp_path / 'crash.sqlite3'}"
    key = make_key(db_url, "t")
    srv = ServerProcess(db_url, env={"TMPDIR": str(spool), "PHYSIOPOSE_WARMUP": "0"}).start()
    try:
        with socket.create_connection(("127.0.0.1", srv.port)) as s:
            s.sendall(
                f"POST /v1/refine HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {key}\r\n"
                "Content-Type: application/json\r\nContent-Length: 100000\r\n\r\n[{".encode()
            )
            for _ in range(300):  # until the worker has made the upload's folder
                if list(spool.glob("physiopose-upload-*")):
                    break
                threading.Event().wait(0.1)
            folders = list(spool.glob("physiopose-upload-*"))
            assert len(folders) == 1, folders
            srv.kill()
        assert folders[0].exists()  # SIGKILL: nothing cleaned up
        srv.start()
        assert not folders[0].exists()
    finally:
        srv.stop()


# --- 3. fair shares between tenants, admission control -----------------------------------------------------------
# (physiopose.service.fairness; its rules one by one, without a server: tests/service/test_fairness.py)
def _open(url: str, key: str, rec, fps: float = 30.0):
    ws = connect(ws_url(url), additional_headers=bearer(key)).__enter__()
    ws.send(json.dumps({"type": "start", "fps": fps, "camera": rec.camera.to_dict()}))
    assert recv(ws)["type"] == "started"
    return ws


def _pace_waits(clock) -> list[float]:
    """Deadlines of the sleeps on ``clock`` due within a second (a stream's pace; the heartbeat's are 10 s away)."""
    now = clock.monotonic()
    return [d for d in clock.pending("sleep") if d < now + 1]


def _nothing_more(ws) -> bool:
    try:
        ws.recv(timeout=0)
    except TimeoutError:
        return True
    return False


@contextlib.contextmanager
def _flooder_and_victim(tmp_path, rec):
    """A server on a clock that stands still, a stream of tenant "flooder" and one of tenant "victim" on it:
    ``(clock, flooder's stream, victim's stream)``; both streams ended (and checked to end) afterwards."""
    from fake_clock import FakeClock
    from service_helpers import ThreadServer

    db_url = f"sqlite:///{tmp_path / 'fair.sqlite3'}"
    keys = {"flooder": make_key(db_url, "flooder"), "victim": make_key(db_url, "victim")}
    clock = FakeClock()
    with ThreadServer(db_url, warmup=False, max_frame_rate=5000.0, clock=clock) as srv:
        a = _open(srv.url, keys["flooder"], rec)
        b = _open(srv.url, keys["victim"], rec)
        yield clock, a, b
        for ws in (a, b):
            ws.send(json.dumps({"type": "end"}))
            assert recv(ws)["type"] == "ended"
            ws.close()


def test_a_flooding_tenants_frames_wait_and_the_other_tenants_do_not(tmp_path, svc_recording):
    """Before: 30 streams of one tenant sending as fast as they could took the other tenants' p99 from 7 ms to
    2.3-4.5 s. Here the flooder's stream sends 20 frames at once, faster than the 30 frames/s it declared, on a
    worker that another tenant's stream shares: it reads its first frame, then the rest wait unread on the
    server's clock, which stands still; the other tenant's frames are answered at once meanwhile; each step of the
    clock by one frame of the flooder's pace lets exactly one more of its frames in, and none is lost."""
    from fake_clock import wait_for

    from physiopose.service.fairness import PACE_HEADROOM

    rec = svc_recording
    rate = 30.0 * (1 + PACE_HEADROOM)
    with _flooder_and_victim(tmp_path, rec) as (clock, a, b):
        for k in range(20):
            a.send(_frame(rec, k, seq=k))
        assert recv(a)["seq"] == 0
        wait_for(lambda: _pace_waits(clock), what="the flooder's pace to hold it back")
        b.send(_frame(rec, 0, seq=0))  # within its own pace: answered although the flooder's frames wait
        assert recv(b)["seq"] == 0
        assert _nothing_more(a)  # its second frame waits: the clock has not moved
        for k in range(1, 20):  # one frame of the pace at a time: one more frame each
            clock.advance(1 / rate + 1e-9)  # (+1e-9: the sums of the clock and of a deadline round apart)
            got = recv(a)
            assert got["type"] == "result" and got["seq"] == k, got
            wait_for(lambda: _pace_waits(clock), what="the next wait")
            assert _nothing_more(a)
        clock.advance(1 / rate)
        b.send(_frame(rec, 1, seq=1))
        assert recv(b)["seq"] == 1


def test_a_binary_batch_spends_its_frames_of_the_pace(tmp_path, svc_recording):
    """The binary protocol alike, counted in frames: after a batch of 4 frames the flooder's next batch waits 4
    frames of its pace (not one), then comes in whole; the other tenant's batch is answered meanwhile."""
    from fake_clock import wait_for

    from physiopose.service import wire
    from physiopose.service.fairness import PACE_HEADROOM

    rec = svc_recording
    rate = 30.0 * (1 + PACE_HEADROOM)

    def batch(t0: int) -> bytes:
        n, w, v = (rec.normalized[t0 : t0 + 4, :, :2], rec.world[t0 : t0 + 4], rec.visibility[t0 : t0 + 4])
        return wire.encode_frames(n, w, v, seq=np.arange(t0, t0 + 4))

    def results(ws) -> list[int]:
        data = ws.recv(timeout=30)
        assert isinstance(data, bytes), data
        return wire.decode_results(data)["seq"].tolist()

    with _flooder_and_victim(tmp_path, rec) as (clock, a, b):
        a.send(batch(0))
        a.send(batch(4))
        assert results(a) == [0, 1, 2, 3]
        wait_for(lambda: _pace_waits(clock), what="the flooder's pace to hold it back")
        b.send(batch(0))
        assert results(b) == [0, 1, 2, 3]
        clock.advance(3 / rate)  # three frames of its pace: not yet
        wait_for(lambda: _pace_waits(clock), what="the flooder's next wait")
        assert _nothing_more(a)
        clock.advance(1 / rate + 1e-9)  # the fourth
        assert results(a) == [4, 5, 6, 7]
        clock.advance(8 / rate)


def test_a_worker_of_one_tenant_never_makes_it_wait(tmp_path, svc_recording):
    """The same flood with no other tenant's stream on the worker: nobody to be fair to, every frame is read at
    once (the clock stands still)."""
    from fake_clock import FakeClock
    from service_helpers import ThreadServer

    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'alone.sqlite3'}"
    key = make_key(db_url, "flooder")
    with ThreadServer(db_url, warmup=False, max_frame_rate=5000.0, clock=FakeClock()) as srv:
        a, a2 = _open(srv.url, key, rec), _open(srv.url, key, rec)
        for k in range(40):
            a.send(_frame(rec, k, seq=k))
        assert [recv(a)["seq"] for _ in range(40)] == list(range(40))
        for ws in (a, a2):
            ws.close()


def test_a_full_worker_refuses_new_streams_and_keeps_the_open_ones(tmp_path, svc_recording):
    """Before: no admission control, a new stream degraded the open ones. Here the CPU budget is tiny (one frame
    fills it, on a clock that stands still): a new stream is closed with 1013 ``server_busy`` after the handshake,
    the open one goes on, and once the clock has moved on (its usage decayed) new streams are admitted again."""
    from fake_clock import FakeClock
    from service_helpers import ThreadServer

    rec = svc_recording
    db_url = f"sqlite:///{tmp_path / 'full.sqlite3'}"
    key = make_key(db_url, "tenant")
    clock = FakeClock()
    with ThreadServer(db_url, warmup=False, worker_busy_share=1e-6, max_frame_rate=5000.0, clock=clock) as srv:
        a = _open(srv.url, key, rec)
        a.send(_frame(rec, 0, seq=0))
        assert recv(a)["seq"] == 0
        with connect(ws_url(srv.url), additional_headers=bearer(key)) as c:
            code, reason, messages = expect_close(c)
        assert code == 1013 and reason.startswith("server_busy"), (code, reason)
        assert messages[0]["code"] == "server_busy" and messages[0]["fatal"] is True
        a.send(_frame(rec, 1, seq=1))
        assert recv(a)["seq"] == 1  # the open stream keeps the worker
        clock.advance(30.0)  # 30 time constants (within the idle timeout): the usage has decayed to nothing
        b = _open(srv.url, key, rec)
        for ws in (a, b):
            ws.send(json.dumps({"type": "end"}))
            assert recv(ws)["type"] == "ended"
            ws.close()


def test_upload_folders_a_killed_server_left_are_removed_when_it_restarts(tmp_path):
    """Issue 22 item 7, end to end: a server killed (SIGKILL) while an upload arrives leaves its
    physiopose-upload-* folder in the temp folder; the restarted server removes it as it starts."""
    import time

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    db_url = f"sqlite:///{tmp_path / 'spool.sqlite3'}"
    key = make_key(db_url, "t")
    srv = ServerProcess(db_url, env={"TMPDIR": str(tmp), "PHYSIOPOSE_WARMUP": "0"}).start()
    try:
        sock = socket.create_connection(("127.0.0.1", srv.port))
        head = (
            "POST /v1/refine?fps=30 HTTP/1.1\r\nHost: x\r\n"
            f"Authorization: Bearer {key}\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n"
        )
        sock.sendall(head.encode() + b"[" * 4096)  # a body that never ends: the job's folder stays open
        deadline = time.monotonic() + 30
        while not list(tmp.glob("physiopose-upload-*")) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = list(tmp.glob("physiopose-upload-*"))
        assert left, "the upload folder was never created"
        srv.kill()
        sock.close()
        assert all(p.exists() for p in left)  # nothing removed it: the process was killed
        srv.start()  # same temp folder
        assert not [p for p in left if p.exists()]
        assert not list(tmp.glob("physiopose-upload-*"))
    finally:
        srv.stop()
