"""The REST handlers' answers are their response models: a non-finite number a handler computed is refused on the
way out (a logged 500 with a one-line detail naming the field), never invalid JSON nor a silent null; finite ones
pass as before. Through the real app (FastAPI's test client, SQLite)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

from fastapi.testclient import TestClient  # noqa: E402
from sqlalchemy import text  # noqa: E402

from physiopose.service import records  # noqa: E402
from physiopose.service.app import create_app  # noqa: E402
from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.service.models import SessionSummary  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402


@pytest.fixture
def app_and_url(tmp_path, monkeypatch):
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    db_url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    app = create_app(db_url, warmup=False)
    storage = Storage(db_url)
    key = create_api_key(storage, "tenant-a")
    storage.close()
    return app, db_url, {"X-API-Key": key}


def _stream(client: TestClient, headers: dict[str, str], n_frames: int = 4) -> str:
    """A recorded stream of ``n_frames`` frames of a synthetic person; returns its session id once it ended."""
    rec = synthetic_recording(n_frames=n_frames, fps=30.0, seed=5)
    with client.websocket_connect(f"/v1/stream?api_key={headers['X-API-Key']}&record=1") as ws:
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
            assert json.loads(ws.receive_text())["type"] == "result"
        ws.send_text(json.dumps({"type": "end"}))
        assert json.loads(ws.receive_text())["type"] == "ended"
    return sid


def _rewrite_record(sid: str, **changes: np.ndarray) -> None:
    """Replace arrays of the spooled record ``sid`` (as a damaged or hand-made spool file would have them)."""
    (path,) = records.spool_dir().glob(f"k*-{sid}.npz")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _assert_refused(r, field: str, caplog: pytest.LogCaptureFixture) -> None:
    assert r.status_code == 500, r.text
    assert r.headers["content-type"] == "application/json"
    detail = r.json()["detail"]  # valid JSON, one line, naming the field and why, not the value
    assert field in detail and "finite number" in detail and "\n" not in detail, detail
    assert "inf" not in detail.replace("infinit", "").lower() and "nan" not in detail.lower(), detail
    logged = [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.ERROR]
    assert any("the response failed its model" in m and field in m for m in logged), logged


def test_a_session_summary_with_an_infinite_duration_is_a_logged_500(app_and_url, caplog):
    app, _db_url, headers = app_and_url
    with TestClient(app) as client:
        sid = _stream(client, headers)
        ok = client.get(f"/v1/sessions/{sid}", headers=headers)
        assert ok.status_code == 200 and ok.json()["frames"] == 4  # the record as the stream left it
        _rewrite_record(sid, time_s=np.array([0.0, 1 / 30, 2 / 30, np.inf]))
        with caplog.at_level(logging.ERROR, logger="physiopose.service"):
            r = client.get(f"/v1/sessions/{sid}", headers=headers)
        _assert_refused(r, "duration_s", caplog)


def test_a_stored_state_with_a_nan_is_a_logged_500_not_a_null(app_and_url, caplog):
    """The store refuses NaN (json.dumps(allow_nan=False)); a row written by something else may still hold one."""
    app, db_url, headers = app_and_url
    with TestClient(app) as client:
        rec = synthetic_recording(n_frames=40, fps=30.0, seed=6)
        with client.websocket_connect(f"/v1/stream?api_key={headers['X-API-Key']}") as ws:
            ws.send_text(json.dumps({"type": "start", "fps": 30.0, "participant_id": "p01"}))
            json.loads(ws.receive_text())
            for t in range(rec.normalized.shape[0]):
                frame = {
                    "type": "frame",
                    "normalized": rec.normalized[t, :, :2].tolist(),
                    "world": rec.world[t].tolist(),
                    "visibility": rec.visibility[t].tolist(),
                }
                ws.send_text(json.dumps(frame))
                json.loads(ws.receive_text())
            ws.send_text(json.dumps({"type": "end"}))
            assert json.loads(ws.receive_text())["stored"]
        good = client.get("/v1/participants/p01", headers=headers)
        assert good.status_code == 200 and set(good.json()["bone_ratios"]["ratios"]) >= {"femur", "tibia"}
        storage = Storage(db_url)
        with storage.engine.begin() as conn:
            state = json.loads(conn.execute(text("SELECT state FROM participants")).scalar_one())
            state["std"]["femur"] = float("nan")
            conn.execute(text("UPDATE participants SET state = :s"), {"s": json.dumps(state)})  # 'NaN' in the text
        storage.close()
        with caplog.at_level(logging.ERROR, logger="physiopose.service"):
            r = client.get("/v1/participants/p01", headers=headers)
        _assert_refused(r, "std.femur", caplog)


def test_a_returned_body_is_checked_against_the_routes_model(app_and_url, caplog):
    """FastAPI's own check of a returned value (ResponseValidationError) is answered the same way."""
    app, _db_url, _headers = app_and_url

    @app.get("/test-only/summary", response_model=SessionSummary)
    async def summary() -> dict:
        return {
            "session_id": "0" * 32,
            "participant_id": None,
            "frames": 2,
            "frames_detected": 2,
            "duration_s": 0.1,
            "fps": float("nan"),
            "truncated": False,
            "truncated_reason": None,
            "range_of_motion_deg": {},
            "downloads": [],
        }

    with TestClient(app) as client, caplog.at_level(logging.ERROR, logger="physiopose.service"):
        r = client.get("/test-only/summary")
    _assert_refused(r, "fps", caplog)
