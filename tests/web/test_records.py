"""Session records and their downloads (no browser): a stream opened with ``?record=1`` through the real app
(FastAPI's test client), the files read back with physiopose.io's readers, tenant isolation, the bounds."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

from fastapi.testclient import TestClient  # noqa: E402

from physiopose import io as pio  # noqa: E402
from physiopose.angles import ANGLE_NAMES  # noqa: E402
from physiopose.service.app import create_app  # noqa: E402
from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402
from physiopose.web import records  # noqa: E402


@pytest.fixture
def client(tmp_path, monkeypatch):
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    db_url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    app = create_app(db_url, warmup=False)
    storage = Storage(db_url)
    keys = {"A": create_api_key(storage, "tenant-a"), "B": create_api_key(storage, "tenant-b")}
    storage.close()
    with TestClient(app) as c:
        c.keys = keys
        yield c


def stream(client, n_frames: int = 12, record: bool = True, gap: int | None = 5) -> tuple[str, list[dict]]:
    """Stream a synthetic person (frame ``gap`` without a person); returns the session id and the results."""
    rec = synthetic_recording(n_frames=n_frames, fps=30.0, seed=3)
    query = f"api_key={client.keys['A']}" + ("&record=1" if record else "")
    results = []
    with client.websocket_connect(f"/v1/stream?{query}") as ws:
        ws.send_text(json.dumps({"type": "start", "fps": 30.0, "camera": {"width": 640, "height": 480}}))
        started = json.loads(ws.receive_text())
        for t in range(n_frames):
            frame = {"type": "frame", "seq": t, "timestamp_s": t / 30.0}
            if t == gap:
                frame.update(normalized=None, world=None, visibility=None)
            else:
                frame.update(
                    normalized=rec.normalized[t, :, :2].tolist(),
                    world=rec.world[t].tolist(),
                    visibility=rec.visibility[t].tolist(),
                )
            ws.send_text(json.dumps(frame))
            results.append(json.loads(ws.receive_text()))
        ws.send_text(json.dumps({"type": "end"}))
        assert json.loads(ws.receive_text())["type"] == "ended"
    return started["session_id"], results


def get(client, path: str, key: str | None = "A"):
    headers = {"X-API-Key": client.keys[key]} if key else {}
    return client.get(path, headers=headers)


def test_downloads_are_what_the_service_refined(client, tmp_path):
    sid, results = stream(client)
    summary = get(client, f"/v1/sessions/{sid}").json()
    assert summary["frames"] == 12 and summary["frames_detected"] == 11 and not summary["truncated"]
    assert summary["duration_s"] == pytest.approx(11 / 30.0)
    knee = [r["angles"]["left_knee_flexion"] for r in results if r["detected"]]
    assert summary["range_of_motion_deg"]["left_knee_flexion"]["range"] == pytest.approx(max(knee) - min(knee))
    for name in ("landmarks.csv", "landmarks.csv.meta.json", "refined.trc", "angles.mot"):
        r = get(client, f"/v1/sessions/{sid}/{name}")
        assert r.status_code == 200, r.text
        assert r.headers["content-disposition"] == f'attachment; filename="{sid[:8]}-{name}"'
        (tmp_path / name).write_bytes(r.content)
    seq = pio.read_landmarks(tmp_path / "landmarks.csv")
    trc = pio.read_trc(tmp_path / "refined.trc")
    mot = pio.read_mot(tmp_path / "angles.mot")
    assert (seq.width, seq.height) == (640, 480)
    np.testing.assert_array_equal(seq.time_s, np.arange(12) / 30.0)
    for k, r in enumerate(results):
        if not r["detected"]:
            assert np.isnan(seq.refined[k]).all() and np.isnan(trc.markers[k]).all()
            continue
        np.testing.assert_array_equal(seq.refined[k], np.array(r["world"]))
        np.testing.assert_array_equal(seq.refined_camera[k], np.array(r["camera_frame"]))
        np.testing.assert_allclose(trc.markers[k], np.array(r["world"]), rtol=0, atol=1e-12)
        assert [mot.columns[a][k] for a in ANGLE_NAMES] == [r["angles"][a] for a in ANGLE_NAMES]


def test_another_tenant_or_no_key_gets_nothing(client):
    sid, _ = stream(client, n_frames=4, gap=None)
    assert get(client, f"/v1/sessions/{sid}").status_code == 200
    other = get(client, f"/v1/sessions/{sid}/landmarks.csv", key="B")
    assert other.status_code == 404 and "no finished session" in other.json()["detail"]
    assert get(client, f"/v1/sessions/{sid}", key="B").status_code == 404
    assert get(client, f"/v1/sessions/{sid}", key=None).status_code == 401
    assert get(client, f"/v1/sessions/{sid}/video.mp4").status_code == 404
    assert get(client, "/v1/sessions/not-a-session-id").status_code == 404


def test_a_stream_without_record_keeps_nothing(client):
    sid, _ = stream(client, n_frames=3, record=False, gap=None)
    assert get(client, f"/v1/sessions/{sid}").status_code == 404
    assert not list((records.spool_dir()).glob("*.npz"))


def fake_session(stream_id: str = "ab" * 16, record: str | None = "1") -> SimpleNamespace:
    return SimpleNamespace(
        stream_id=stream_id,
        ws=SimpleNamespace(query_params={"record": record} if record else {}),
        refiner=SimpleNamespace(fps=30.0, camera=SimpleNamespace(width=640, height=480)),
        principal=SimpleNamespace(tenant_id=7, tenant="t"),
        participant_id=None,
    )


def result_for(t: int) -> tuple[SimpleNamespace, dict]:
    msg = SimpleNamespace(normalized=None, world=None, visibility=None, timestamp_s=t / 30.0)
    payload = {"frame": t, "timestamp_s": t / 30.0, "detected": False, "world": None, "camera_frame": None}
    payload["angles"] = dict.fromkeys(ANGLE_NAMES)
    return msg, payload


def test_record_is_bounded_and_truncation_is_said(monkeypatch, tmp_path):
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    monkeypatch.setattr(records, "MAX_FRAMES", 5)
    s = fake_session()
    for t in range(9):
        records.on_frame(s, *result_for(t))
    live = records._live[s.stream_id]
    assert len(live) == 5 and live.truncated
    path = records.write_spool(records._live.pop(s.stream_id))
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert os.stat(path.parent).st_mode & 0o777 == 0o700
    rec = records.load(s.stream_id, 7)
    assert rec.frames == 5 and rec.summary()["truncated"]
    with pytest.raises(records.RecordError):
        records.load(s.stream_id, 8)  # another tenant's id


def test_unrecorded_stream_and_expired_records(monkeypatch, tmp_path):
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    s = fake_session(record=None)
    records.on_frame(s, *result_for(0))
    assert s.stream_id not in records._live
    records._declined.discard(s.stream_id)
    s = fake_session("cd" * 16)
    records.on_frame(s, *result_for(0))
    records.write_spool(records._live.pop(s.stream_id))
    assert records.purge() == 0
    assert records.purge(now=10**12) == 1
    with pytest.raises(records.RecordError):
        records.load(s.stream_id, 7)


def test_a_spool_folder_others_can_read_is_refused(monkeypatch, tmp_path):
    d = tmp_path / "shared"
    d.mkdir(mode=0o755)
    d.chmod(0o755)
    monkeypatch.setenv(records.ENV_DIR, str(d))
    with pytest.raises(records.RecordError, match="mode 0700"):
        records.spool_dir()


def test_missing_assets_page_names_the_command(monkeypatch, tmp_path):
    from physiopose import web

    monkeypatch.setenv(web.ENV_MODULES, str(tmp_path / "empty"))
    app = create_app(f"sqlite:///{tmp_path / 's.sqlite3'}", warmup=False)
    with TestClient(app) as c:
        r = c.get("/")
        assert r.status_code == 503 and "npm ci --prefix web" in r.text
        assert c.get("/vendor/pose/pose.js").status_code == 404
        assert c.get("/web/app.js").status_code == 200  # the page's own files are package data
        for path in ("/vendor/pose/README.md", "/vendor/three/package.json", "/web/index.html", "/web/..%2Fapp.js"):
            assert c.get(path).status_code == 404, path
