"""The device page in a real browser (headless Chromium + Playwright) against a real ``physiopose serve``.

Every request and WebSocket message the page sends is recorded and checked: only landmarks leave the page (JSON, or
frames in the binary format, which holds nothing else), and only to the service's own address.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest

from physiopose.engine.angles import ANGLE_NAMES
from physiopose.engine.skeleton import BONE_TYPES
from physiopose.service import wire

pytestmark = pytest.mark.usefixtures("web_requirements")

CLIENT_KEYS = {
    "start": {"type", "participant_id", "fps", "camera"},
    "frame": {"type", "seq", "timestamp_s", "normalized", "world", "visibility"},
    "end": {"type"},
}
# a run of base64/hex characters this long is no landmark number: an image or blob would show as one
_ENCODED_RUN = re.compile(r"[A-Za-z0-9+/=_-]{48,}")


@dataclass
class Monitor:
    """Everything one browser context sends (HTTP requests, WebSocket messages) and the messages it receives."""

    requests: list[Any] = field(default_factory=list)
    sockets: list[str] = field(default_factory=list)
    sent: list[Any] = field(default_factory=list)
    received: list[dict] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    console: list[str] = field(default_factory=list)
    """Every console message, as ``type: text`` (MediaPipe's warnings, the browser's failed loads)."""

    def attach(self, ctx: Any, page: Any) -> None:
        ctx.on("request", self.requests.append)
        page.on("pageerror", lambda e: self.errors.append(str(e)))
        page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
        page.on("websocket", self._socket)

    def _socket(self, ws: Any) -> None:
        self.sockets.append(ws.url)
        ws.on("framesent", self.sent.append)
        ws.on("framereceived", lambda p: self.received.extend(decode_received(p)))

    def frames_sent(self) -> list[dict]:
        return [m for m in map(decode_sent, self.sent) if m.get("type") == "frame"]

    def results(self) -> list[dict]:
        return [m for m in self.received if m.get("type") == "result"]

    def check_only_landmarks_left(self, base_url: str) -> None:
        """No image, blob or encoded frame in anything the page sent; nothing sent to another host."""
        host = urlsplit(base_url).netloc
        assert self.requests, "no request recorded"
        for r in self.requests:
            u = urlsplit(r.url)
            assert u.scheme in ("http", "ws", "data", "blob"), r.url
            if u.scheme in ("http", "ws"):
                assert u.netloc == host, f"request to another host: {r.url}"
            assert r.method == "GET", f"{r.method} {r.url}"
            assert r.post_data_buffer is None, f"{r.url} carried a body"
        for url in self.sockets:
            assert urlsplit(url).netloc == host and urlsplit(url).path == "/v1/stream", url
        assert self.sent, "nothing sent on the WebSocket"
        for payload in self.sent:
            if isinstance(payload, bytes):  # a binary frames message: exactly the format's size, nothing else
                assert len(payload) == wire.frames_size(1, 4), f"a binary message of {len(payload)} bytes"
                m = decode_sent(payload)
                assert m["normalized"] is None or np.isfinite(m["world"]).all()
                continue
            assert len(payload) < 8192, f"a {len(payload)}-character message"
            assert not _ENCODED_RUN.search(payload), f"encoded data in {payload[:120]}"
            m = json.loads(payload)
            assert set(m) <= CLIENT_KEYS[m["type"]], sorted(m)
            if m["type"] == "frame" and m["normalized"] is not None:
                assert len(m["normalized"]) == len(m["world"]) == len(m["visibility"]) == 33
                assert all(len(p) == 2 for p in m["normalized"]) and all(len(p) == 3 for p in m["world"])
                assert all(isinstance(v, (int, float)) for p in m["world"] for v in p)


def decode_sent(payload: str | bytes) -> dict:
    """A message the page sent, as JSON's dict (a binary frames message of one frame too)."""
    if isinstance(payload, str):
        return json.loads(payload)
    b = wire.decode_frames(payload, max_frames=1)
    person = not np.isnan(b.world[0]).all()
    ts = float(b.timestamp_s[0])
    return {
        "type": "frame",
        "seq": int(b.seq[0]),
        "timestamp_s": None if math.isnan(ts) else ts,
        "normalized": b.normalized[0].astype(float).tolist() if person else None,
        "world": b.world[0].astype(float).tolist() if person else None,
        "visibility": b.visibility[0].astype(float).tolist() if person else None,
    }


def decode_received(payload: str | bytes) -> list[dict]:
    """A message the page received, as JSON's dicts (a binary results message: one per frame, as the page reads
    it: NaN as None, float32 values as the numbers they are)."""
    if isinstance(payload, str):
        return [json.loads(payload)]
    r = wire.decode_results(payload)

    def num(v: float) -> float | None:
        return None if math.isnan(v) else v

    out = []
    for k in range(r["frame"].shape[0]):
        detected = bool(r["detected"][k])
        out.append(
            {
                "type": "result",
                "frame": int(r["frame"][k]),
                "seq": None if r["seq"][k] == wire.NO_SEQ else int(r["seq"][k]),
                "timestamp_s": num(float(r["timestamp_s"][k])),
                "detected": detected,
                "world": r["world"][k].astype(float).tolist() if detected else None,
                "camera_frame": r["camera_frame"][k].astype(float).tolist() if detected else None,
                "angles": {a: num(float(v)) for a, v in zip(ANGLE_NAMES, r["angles"][k].tolist(), strict=True)},
                "bone_ratios": dict(zip(BONE_TYPES, r["bone_ratios"][k].astype(float).tolist(), strict=True)),
                "swapped": [bool(x) for x in r["swapped"][k]],
                "cost": num(float(r["cost"][k])),
                "iterations": int(r["iterations"][k]),
                "server_ms": float(r["server_ms"][k]),
            }
        )
    return out


def open_page(launch: Any, server: Any, camera: Path | None = None, key: str | None = None, **kw: Any) -> Any:
    ctx = launch(camera=camera, **kw)
    page = ctx.new_page()
    mon = Monitor()
    mon.attach(ctx, page)
    page.goto(server.url + "/")
    page.fill("#key", key if key is not None else server.keys["A"])
    page.click("#connect")
    return page, mon


def state(page: Any) -> str:
    return page.evaluate("window.physiopose.state")


def wait_state(page: Any, name: str, timeout_s: float = 20.0, also: str = "true") -> str:
    """Wait until the page's state is ``name`` (and the JavaScript condition ``also`` holds); its state line's text
    at that moment (read in the page at once: the line shows the latest event and may have moved on by a later
    read)."""
    text = 'document.getElementById("state").textContent'
    return page.wait_for_function(
        f"() => window.physiopose.state === {json.dumps(name)} && ({also}) ? {text} : false", timeout=timeout_s * 1000
    ).json_value()


def shown_angles(page: Any) -> dict[str, Any]:
    """The angle cells as one snapshot: the frame they show, the number, and the text."""
    return page.evaluate(
        """() => Object.fromEntries([...document.querySelectorAll('#angles td.value')].map(td =>
             [td.id.slice(6), {frame: Number(td.dataset.frame), value: td.dataset.value, text: td.textContent}]))"""
    )


def check_shown_equal_returned(shown: dict[str, Any], results: list[dict]) -> None:
    frames = {shown[a]["frame"] for a in ANGLE_NAMES}
    assert len(frames) == 1, f"the angle cells show different frames: {frames}"
    frame = frames.pop()
    result = next(r for r in results if r["frame"] == frame)
    for a in ANGLE_NAMES:
        v = result["angles"][a]
        if v is None:
            assert shown[a]["value"] == "" and shown[a]["text"] == "–"
            continue
        assert float(shown[a]["value"]) == v, a  # the very number the service returned
        assert abs(float(shown[a]["text"]) - v) <= 0.05 + 1e-9, (a, shown[a]["text"], v)


def test_camera_session_refined_downloads_and_privacy(device_server, demo_y4m, launch, artefact_dir, tmp_path):
    page, mon = open_page(launch, device_server, camera=demo_y4m)
    wait_state(page, "ready")
    page.fill("#new-participant", "web-p1")
    page.click("#add-participant")
    page.click("#start")
    page.wait_for_function("window.physiopose.refined >= 40", timeout=60000)
    live = shown_angles(page)
    page.screenshot(path=str(artefact_dir / "device_page_live.png"))
    page.click("#stop")
    page.wait_for_function("window.physiopose.finished", timeout=20000)
    page.screenshot(path=str(artefact_dir / "device_page_summary.png"), full_page=True)
    stats = page.evaluate(
        "(({page2d, lastResult, rttSamples, e2eSamples, blazeposeSamples, ...s}) => s)(window.physiopose)"
    )
    assert not mon.errors, mon.errors
    # the service offers the binary frame format: the page's frames went in it (one float32 frame per message)
    assert stats["protocol"] == "binary" and any(isinstance(p, bytes) for p in mon.sent)

    # the person was detected, every frame taken was sent, and the service refined >= 90 % of those
    sent = mon.frames_sent()
    with_person = [m for m in sent if m["normalized"] is not None]
    results = mon.results()
    assert stats["detected"] >= 0.5 * stats["captured"] > 0, stats
    assert stats["captured"] == stats["sent"] == len(sent) and stats["unsent"] == 0, stats
    refined = [r for r in results if r["detected"]]
    assert len(refined) >= 0.9 * len(with_person) and len(with_person) >= 40, (len(refined), len(with_person))
    assert stats["refined"] == len(refined)

    # the angles shown are the ones the service returned (live, and the last frame after stopping)
    check_shown_equal_returned(live, results)
    final = shown_angles(page)
    check_shown_equal_returned(final, results)
    assert final[ANGLE_NAMES[0]]["frame"] == results[-1]["frame"]
    ratios = page.evaluate("document.getElementById('ratio-femur').textContent")
    assert ratios == f"{results[-1]['bone_ratios']['femur']:.4f}"

    mon.check_only_landmarks_left(device_server.url)

    # the summary and the files are the service's, from what it refined
    summary = stats["summary"]
    assert summary["frames"] == len(results) and summary["frames_detected"] == len(refined)
    knee = np.array([r["angles"]["left_knee_flexion"] for r in refined], dtype=float)
    rom = summary["range_of_motion_deg"]["left_knee_flexion"]
    assert rom["range"] == pytest.approx(np.nanmax(knee) - np.nanmin(knee), abs=1e-9)
    assert page.locator("#rom tbody tr").count() == len(ANGLE_NAMES)
    files = {}
    for name in ("landmarks.csv", "landmarks.csv.meta.json", "refined.trc", "angles.mot"):
        with page.expect_download() as dl:
            page.click(f"#downloads button[data-name='{name}']")
        files[name] = tmp_path / name
        dl.value.save_as(files[name])
    check_downloads(files, results)

    # the participant now has learnt ratios, shown for reuse by the next session
    page.click("#connect")
    wait_state(page, "ready")
    page.select_option("#participant", "web-p1")
    page.wait_for_function("document.getElementById('stored-ratios').textContent.startsWith('Learnt over')")
    stored = page.text_content("#stored-ratios")
    assert f"femur {results[-1]['bone_ratios']['femur']:.3f}" in stored, stored


def check_downloads(files: dict[str, Path], results: list[dict]) -> None:
    from physiopose import io as pio

    seq = pio.read_landmarks(files["landmarks.csv"])
    trc = pio.read_trc(files["refined.trc"])
    mot = pio.read_mot(files["angles.mot"])
    assert len(seq.time_s) == len(trc.time_s) == len(mot.time_s) == len(results)
    for k, r in enumerate(results):
        if not r["detected"]:
            assert np.isnan(seq.refined[k]).all()
            continue
        world = np.array(r["world"], dtype=float)
        np.testing.assert_array_equal(seq.refined[k], world)
        np.testing.assert_array_equal(seq.refined_camera[k], np.array(r["camera_frame"], dtype=float))
        np.testing.assert_allclose(trc.markers[k], world, rtol=0, atol=1e-12)
        for a in ANGLE_NAMES:
            if r["angles"][a] is not None:
                assert mot.columns[a][k] == r["angles"][a]


def test_video_file_landmarks_agree_with_python_capture(device_server, demo_webm, launch):
    """The page's BlazePose (WebAssembly, full model) on the demo clip, frame by frame, against physiopose.capture
    (mediapipe's Python solution, full model) on the same frames: median distance in pixels."""
    from physiopose.capture import extract_landmarks

    page, mon = open_page(launch, device_server)
    wait_state(page, "ready")
    page.check("input[name=source][value=file]")
    page.set_input_files("#file", str(demo_webm))
    page.select_option("#model", "1")
    page.click("#start")
    page.wait_for_function("window.physiopose.finished || window.physiopose.state === 'bad_file'", timeout=120000)
    assert state(page) == "stopped", page.text_content("#state")
    stats = page.evaluate(
        "({n: window.physiopose.fileFrames, page2d: window.physiopose.page2d, sent: window.physiopose.sent})"
    )
    results = mon.results()
    n = 60
    assert stats["n"] == n and stats["sent"] == n and len(results) == n, (stats["n"], stats["sent"], len(results))
    mon.check_only_landmarks_left(device_server.url)

    cap = extract_landmarks(demo_webm, model="full")
    assert cap.normalized.shape[0] == n
    page2d = np.full((n, 33, 2), np.nan)
    for i, pts in enumerate(stats["page2d"]):
        if pts is not None:
            page2d[i] = pts
    px = np.array([cap.width, cap.height], dtype=float)

    def median_px(offset: int) -> float:
        """Median distance (pixels) between the page's frame i + offset and the capture's frame i."""
        a = page2d[max(0, offset) : n + min(0, offset)]
        b = cap.normalized[max(0, -offset) : n - max(0, offset), :, :2]
        return float(np.nanmedian(np.linalg.norm((a - b) * px, axis=-1)))

    both = ~np.isnan(page2d[:, 0, 0]) & ~np.isnan(cap.normalized[:, 0, 0])
    d0, before, after = median_px(0), median_px(-1), median_px(1)
    print(
        f"page vs Python capture: person in {both.sum()}/{n} frames by both, median {d0:.2f} px "
        f"(the neighbouring frames: {before:.2f} / {after:.2f} px)"
    )
    assert both.sum() >= 0.9 * n
    assert d0 < 2.0  # measured 0.4-0.6 px: the same model, WebAssembly vs Python
    assert d0 < 0.5 * min(before, after), "the page's frame i is not the capture's frame i"


def test_key_rejected(device_server, launch):
    page, mon = open_page(launch, device_server, key="ppk_000000000000_" + "x" * 43)
    assert "Key rejected" in wait_state(page, "key_rejected")
    assert page.is_disabled("#start")


def test_no_person_in_view(device_server, empty_y4m, launch):
    page, mon = open_page(launch, device_server, camera=empty_y4m)
    wait_state(page, "ready")
    page.click("#start")
    assert "No person in view" in wait_state(page, "no_person", 40)
    page.click("#stop")
    page.wait_for_function("window.physiopose.finished", timeout=20000)
    frames = mon.frames_sent()
    assert frames and all(m["normalized"] is None for m in frames)
    assert all(not r["detected"] for r in mon.results())


def test_no_camera_permission(device_server, demo_y4m, launch):
    page, mon = open_page(launch, device_server, camera=demo_y4m, fake_ui=False)
    page.context.clear_permissions()
    wait_state(page, "ready")
    page.click("#start")
    page.wait_for_function("['no_camera_permission', 'no_camera'].includes(window.physiopose.state)", timeout=20000)
    assert state(page) == "no_camera_permission", page.text_content("#state")
    assert not mon.sockets, "no stream without a camera"


def test_server_unreachable_reconnects_and_counts_unsent(device_server, demo_y4m, launch):
    """The stream is cut after 10 frames and the next two connections fail (closed as an unreachable server's
    would be); the page keeps running BlazePose, counts the frames it could not send, reconnects with back-off and
    streams again."""
    attempts = []

    def route(ws: Any) -> None:
        attempts.append(ws.url)
        if len(attempts) in (2, 3):
            ws.close()
            return
        server = ws.connect_to_server()
        frames = {"n": 0}

        def to_server(message: Any) -> None:
            if len(attempts) == 1 and decode_sent(message).get("type") == "frame":
                frames["n"] += 1
                if frames["n"] > 10:
                    server.close()
                    ws.close()
                    return
            server.send(message)

        ws.on_message(to_server)
        server.on_message(ws.send)

    ctx = launch(camera=demo_y4m)
    page = ctx.new_page()
    page.route_web_socket(re.compile(r".*/v1/stream.*"), route)
    page.goto(device_server.url + "/")
    page.fill("#key", device_server.keys["A"])
    page.click("#connect")
    wait_state(page, "ready")
    page.click("#start")
    assert "not sent" in wait_state(page, "unreachable", 60)
    page.wait_for_function("window.physiopose.sessions.length === 2 && window.physiopose.refined >= 15", timeout=60000)
    page.click("#stop")
    page.wait_for_function("window.physiopose.finished", timeout=20000)
    s = page.evaluate("(({captured: c, sent: s, unsent: u, reconnects: r}) => ({c, s, u, r}))(window.physiopose)")
    assert len(attempts) == 4 and s["r"] == 3, (attempts, s)
    assert s["u"] > 0 and s["c"] == s["s"] + s["u"], s  # every frame taken was either sent or counted


def test_rate_limited_state(device_server, demo_y4m, launch):
    """The service's ``rate_limited`` answers (here: every third frame's answer replaced by one) are shown and
    counted."""
    n = {"frames": 0}

    def route(ws: Any) -> None:
        server = ws.connect_to_server()

        def to_server(message: Any) -> None:
            m = decode_sent(message)
            if m.get("type") == "frame":
                n["frames"] += 1
                if n["frames"] % 3 == 0:
                    ws.send(
                        json.dumps(
                            {
                                "type": "error",
                                "code": "rate_limited",
                                "seq": m.get("seq"),
                                "fatal": False,
                                "message": "more than 60 frames/s; frame dropped",
                            }
                        )
                    )
                    return
            server.send(message)

        ws.on_message(to_server)
        server.on_message(ws.send)

    ctx = launch(camera=demo_y4m)
    page = ctx.new_page()
    page.route_web_socket(re.compile(r".*/v1/stream.*"), route)
    page.goto(device_server.url + "/")
    page.fill("#key", device_server.keys["A"])
    page.click("#connect")
    wait_state(page, "ready")
    page.click("#start")
    # the state line shows the latest event: three frames without a person in the clip replace "Rate limited" by
    # "No person in view" until the next rate-limited answer, so it is read when it says rate_limited
    shown_text = wait_state(page, "rate_limited", 60, also="window.physiopose.rateLimited >= 2")
    m = re.search(r"Rate limited: the service dropped (\d+) frame", shown_text)
    assert m and int(m[1]) >= 2, shown_text
    page.click("#stop")
    page.wait_for_function("window.physiopose.finished", timeout=20000)
    shown = page.evaluate("window.physiopose.rateLimited")
    assert n["frames"] // 3 - 1 <= shown <= n["frames"] // 3, (shown, n)
    assert math.isfinite(page.evaluate("window.physiopose.fps"))


# --------------------------------------------------------------------------------------------------------------
# issue 24: the file's frame rate, BlazePose's time stamps, a change of person, a new participant's 404
# --------------------------------------------------------------------------------------------------------------
def open_file(launch: Any, server: Any, clip: Path) -> tuple[Any, Monitor]:
    """The page with ``clip`` chosen as its video file (its rate read) and BlazePose's lite model."""
    page, mon = open_page(launch, server)
    wait_state(page, "ready")
    page.check("input[name=source][value=file]")
    page.set_input_files("#file", str(clip))
    page.wait_for_function("window.physiopose.fileFps !== null", timeout=20000)
    page.select_option("#model", "0")
    return page, mon


def run_file(page: Any) -> None:
    page.click("#start")
    page.wait_for_function("window.physiopose.finished", timeout=120000)
    page.evaluate("window.physiopose.finished = false")


def test_video_file_rate_read_from_the_file(device_server, switch_webm, launch):
    page, _ = open_file(launch, device_server, switch_webm)
    assert page.evaluate("window.physiopose.fileFps") == 60
    assert page.input_value("#file-fps") == "60" and "60 frames/s read from the file" in page.text_content(
        "#file-fps-hint"
    )
    run_file(page)
    assert page.evaluate("window.physiopose.fileFrames") == 60  # every frame of the 60 fps file


def test_pose_time_stamps_increase_across_runs(device_server, switch_webm, launch):
    page, mon = open_file(launch, device_server, switch_webm)
    for _ in range(2):  # twice: the second run's time line follows the first's
        run_file(page)
    stamps = page.evaluate("window.physiopose.poseTimestamps")
    assert len(stamps) == 50 and all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert not [m for m in mon.console if "New timestamp" in m], mon.console[:5]


def test_person_change_warned_on_the_switch_clip(device_server, switch_webm, launch):
    """The man on the box, then (at 0.5 s) the same frames shifted by half the width: the page's BlazePose loses
    him and, 11 frames later (measured), finds the woman where he stood (3.7-3.8 torso lengths from his last hip
    mid-point). One warning, at the first frame with her."""
    page, _ = open_file(launch, device_server, switch_webm)
    run_file(page)
    page2d = page.evaluate("window.physiopose.page2d")
    assert any(page2d[:30]), "no person before the switch"
    first_after = next((i for i in range(30, 60) if page2d[i] is not None), None)
    assert first_after is not None, "no person after the switch"
    changes = page.evaluate("window.physiopose.warnings")
    assert [w["kind"] for w in changes] == ["person_change"], changes
    assert f"may have changed at {first_after / 60:.2f} s (the hip mid-point jumped" in changes[0]["text"]
    assert page.is_visible("#warnings")


# the page's person-change rule (PersonTracker) on given landmarks, against physiopose.people.person_segments
W, H, TORSO = 640, 360, 40.0
RUN_RULE = """({cases, fps, width, height}) => cases.map((frames) => {
    const tracker = new window.physiopose.PersonTracker();
    const out = [];
    frames.forEach((f, i) => {
        const why = tracker.update(f && f.map(([x, y]) => ({x, y})), i / fps, width, height);
        if (why) out.push([i, why.includes("jumped") ? "jump" : "size"]);
    });
    return out;
})"""


def run_rule(page: Any, cases: list[list[np.ndarray | None]], fps: int) -> list[list[Any]]:
    """The changes the page's PersonTracker finds in each case, frame ``i`` at ``i / fps`` s: [frame, why]."""
    page.wait_for_function("() => typeof window.physiopose?.PersonTracker === 'function'")
    frames = [[None if f is None else f.tolist() for f in case] for case in cases]
    return page.evaluate(RUN_RULE, {"cases": frames, "fps": fps, "width": W, "height": H})


def _pose(hip: tuple[float, float], torso: float) -> np.ndarray:
    """33 landmarks (image fractions): hips 20 px either side of ``hip`` (pixels), shoulders ``torso`` px above."""
    xy = np.tile(np.asarray(hip, float), (33, 1))
    xy[[23, 24], 0] += (-20, 20)
    xy[[11, 12]] = xy[[23, 24]] - (0, torso)
    return xy / (W, H)


def _rule_cases() -> list[list[np.ndarray | None]]:
    """Frames (33 landmarks or None: no person) just either side of each limit of the rule, a frame with a torso of
    no length, and a random walk with gaps and jumps."""
    cases: list[list[np.ndarray | None]] = []
    for gap in range(7):  # the hip's jump, with ``gap`` frames without a person before it
        for k in (0.97, 1.03):
            jump = (1.5 + 0.25 * gap) * k * TORSO
            cases.append([_pose((200, 200), TORSO)] * 3 + [None] * gap + [_pose((200 + jump, 200), TORSO)] * 2)
    for gap, ratios in ((0, (1.95, 2.05)), (1, (1.55, 1.65)), (3, (1.55, 1.65))):  # the torso's length
        for r in ratios:
            cases.append([_pose((300, 250), TORSO)] * 3 + [None] * gap + [_pose((300, 250), TORSO * r)] * 2)
    flat = _pose((200, 200), 0.0)  # shoulders on the hips: a frame without a person (a gap), for both
    for jump in (1.85, 2.15):  # the limit after two such frames: 2.0
        cases.append([_pose((200, 200), TORSO), flat, flat, _pose((200 + jump * TORSO, 200), TORSO)])
    rng = np.random.default_rng(24)
    hip, torso, walk = np.array([320.0, 200.0]), TORSO, []
    for _ in range(300):
        u = rng.random()
        if u < 0.1:
            walk.append(None)
            continue
        if u < 0.16:
            hip = np.array([rng.uniform(60, 580), rng.uniform(80, 300)])
            torso = rng.uniform(25, 90)
        hip = hip + rng.normal(0, 3, 2)
        walk.append(_pose(tuple(hip), torso))
    cases.append(walk)
    return cases


def _cli_changes(frames: list[np.ndarray | None]) -> list[list[Any]]:
    """Where physiopose.people.person_segments starts a new person, and why ("jump" or "size")."""
    from physiopose.people import person_segments

    arr = np.stack([np.full((33, 2), np.nan) if f is None else f for f in frames])
    return [[s.first_frame, "jump" if "jumped" in s.reason else "size"] for s in person_segments(arr, W, H)[1:]]


def test_person_change_rule_is_the_clis_at_30_fps(device_server, launch):
    page, _ = open_page(launch, device_server)
    cases = _rule_cases()
    expected = [_cli_changes(frames) for frames in cases]
    assert sum(map(len, expected)) >= 20 and sum(not e for e in expected) >= 8  # changes and near misses
    assert run_rule(page, cases, 30) == expected


def test_person_change_rule_counts_the_gap_in_seconds(device_server, launch):
    """At 60 frames/s (each frame of the 30 frames/s cases twice) the page finds the same changes at the same
    times: the allowance grows with the time without a person, not with the frames missed."""
    page, _ = open_page(launch, device_server)
    cases = [[f for f in frames for _ in (0, 1)] for frames in _rule_cases()]
    expected = [[[2 * i, why] for i, why in _cli_changes(frames[::2])] for frames in cases]
    # counted in frames (person_segments on the 60 frames/s frames), a jump just over the limit after a gap is no
    # change: the cases tell the two rules apart
    assert [_cli_changes(frames) for frames in cases] != expected
    assert run_rule(page, cases, 60) == expected


def test_a_new_participant_is_not_looked_up(device_server, launch):
    page, mon = open_page(launch, device_server)
    wait_state(page, "ready")
    page.fill("#new-participant", "P-new-24")
    page.click("#add-participant")
    page.wait_for_function("document.getElementById('stored-ratios').textContent.startsWith('New participant')")
    assert not [r.url for r in mon.requests if "/v1/participants/P-new-24" in r.url]
    assert not [m for m in mon.console if "404" in m], mon.console
