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
from service_helpers import stream_synthetic  # noqa: E402

from physiopose import io as pio  # noqa: E402
from physiopose.engine.angles import ANGLE_NAMES  # noqa: E402
from physiopose.service import records  # noqa: E402
from physiopose.service.app import create_app  # noqa: E402
from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402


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
    started, results, _ = stream_synthetic(client, client.keys["A"], n_frames, record=record, gap=gap, seed=3)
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
    from physiopose.service import page_assets

    monkeypatch.setenv(page_assets.ENV_MODULES, str(tmp_path / "empty"))
    app = create_app(f"sqlite:///{tmp_path / 's.sqlite3'}", warmup=False)
    with TestClient(app) as c:
        r = c.get("/")
        assert r.status_code == 503 and "npm ci --prefix device-page-npm" in r.text
        assert c.get("/vendor/pose/pose.js").status_code == 404
        assert c.get("/web/app.js").status_code == 200  # the page's own files are package data
        for path in ("/vendor/pose/README.md", "/vendor/three/package.json", "/web/index.html", "/web/..%2Fapp.js"):
            assert c.get(path).status_code == 404, path


def stream_all(client, key: str, n_frames: int) -> tuple[str, list[dict], list[dict]]:
    """Stream ``n_frames`` frames with ?record=1, then end; returns (session id, results, error messages)."""
    rec = synthetic_recording(n_frames=n_frames, fps=30.0, seed=4)
    results, errors = [], []
    with client.websocket_connect(f"/v1/stream?api_key={client.keys[key]}&record=1") as ws:
        ws.send_text(json.dumps({"type": "start", "fps": 30.0, "camera": {"width": 640, "height": 480}}))
        sid = json.loads(ws.receive_text())["session_id"]
        for t in range(n_frames):
            frame = {
                "type": "frame",
                "seq": t,
                "timestamp_s": t / 30.0,
                "normalized": rec.normalized[t, :, :2].tolist(),
                "world": rec.world[t].tolist(),
                "visibility": rec.visibility[t].tolist(),
            }
            ws.send_text(json.dumps(frame))
        ws.send_text(json.dumps({"type": "end"}))
        while (m := json.loads(ws.receive_text()))["type"] != "ended":
            (results if m["type"] == "result" else errors).append(m)
    return sid, results, errors


def test_a_keys_records_are_capped_in_total(client, monkeypatch):
    """Issue 22 item 7: before, a key's finished records had no total cap (3,510 B a frame, 32 streams a key).
    Now its spool (finished and live records) stops at PHYSIOPOSE_RECORD_KEY_BYTES: the record is truncated with
    its reason, the stream gets one non-fatal record_truncated message and goes on; other keys are unaffected."""
    cap = records.NPZ_OVERHEAD + 10 * records.BYTES_PER_FRAME + 100
    monkeypatch.setattr(records, "MAX_KEY_BYTES", cap)
    sid, results, errors = stream_all(client, "A", 15)
    assert len(results) == 15  # every frame refined and answered
    assert [e["code"] for e in errors] == ["record_truncated"], errors
    assert not errors[0]["fatal"] and errors[0]["seq"] == 10
    assert "PHYSIOPOSE_RECORD_KEY_BYTES" in errors[0]["message"] and len(errors[0]["message"]) <= 300
    summary = get(client, f"/v1/sessions/{sid}").json()
    assert summary["frames"] == 10 and summary["truncated"] and summary["truncated_reason"] == "key_bytes"
    spool = sum(f.stat().st_size for f in records.spool_dir().glob("*.npz"))
    assert spool <= cap
    # the key's spool is full: the next stream's record stops at once (nothing is written), the stream does not
    sid2, results2, errors2 = stream_all(client, "A", 3)
    assert len(results2) == 3 and [e["code"] for e in errors2] == ["record_truncated"]
    assert errors2[0]["seq"] == 0
    assert get(client, f"/v1/sessions/{sid2}").status_code == 404
    # another key (here of another tenant) has a spool of its own
    sid3, results3, errors3 = stream_all(client, "B", 5)
    assert not errors3
    assert get(client, f"/v1/sessions/{sid3}", key="B").json()["frames"] == 5


def test_records_of_one_key_written_by_two_workers_stay_within_its_cap(monkeypatch, tmp_path):
    """Two workers' live records of one key (each opened when the spool was empty) are cut when written, under
    the spool's lock, to what the key's cap leaves."""
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    cap = records.NPZ_OVERHEAD * 2 + 10 * records.BYTES_PER_FRAME
    monkeypatch.setattr(records, "MAX_KEY_BYTES", cap)
    monkeypatch.setattr(records, "_live_key_frames", {})  # (other tests' fake sessions never release)
    a, b = fake_session("aa" * 16), fake_session("bb" * 16)
    for s in (a, b):
        for t in range(8):
            records.on_frame(s, *result_for(t))
    rec_a, rec_b = records._live.pop(a.stream_id), records._live.pop(b.stream_id)
    assert (len(rec_a), len(rec_b)) == (8, 3)  # this worker counted a's live frames against b
    rec_b.key_spooled = rec_a.key_spooled = 0  # as if each worker saw an empty spool
    assert records.write_spool(rec_a) is not None
    path_b = records.write_spool(rec_b)
    assert path_b is not None
    loaded = records.load(b.stream_id, 7)
    assert 0 < loaded.frames < 8 and loaded.summary()["truncated_reason"] == "key_bytes"
    assert records.key_spool_bytes(-1) <= cap
