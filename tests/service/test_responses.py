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
from service_helpers import stream_synthetic  # noqa: E402
from sqlalchemy import text  # noqa: E402

from physiopose.service import records  # noqa: E402
from physiopose.service.app import create_app  # noqa: E402
from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.service.models import SessionSummary  # noqa: E402


@pytest.fixture
def app_and_url(tmp_path, monkeypatch):
    monkeypatch.setenv(records.ENV_DIR, str(tmp_path / "records"))
    db_url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    app = create_app(db_url, warmup=False)
    storage = Storage(db_url)
    key = create_api_key(storage, "tenant-a")
    storage.close()
    return app, db_url, {"X-API-Key": key}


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
        started, results, _ = stream_synthetic(client, headers["X-API-Key"], 4, seed=5)
        assert [r["type"] for r in results] == ["result"] * 4
        sid = started["session_id"]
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
        ended = stream_synthetic(
            client, headers["X-API-Key"], 40, record=False, seed=6, start={"fps": 30.0, "participant_id": "p01"}
        )[2]
        assert ended["stored"]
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
