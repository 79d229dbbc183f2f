"""Fixtures for the service tests: real servers (uvicorn subprocesses), real SQLite files, synthetic people."""

from __future__ import annotations

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("websockets")
pytest.importorskip("httpx")

from service_helpers import ServerProcess, make_key  # noqa: E402

from physiopose.synthetic import synthetic_recording  # noqa: E402


@pytest.fixture(scope="session")
def svc_recording():
    """Five seconds of a synthetic person with a gap of four frames without a person."""
    rec = synthetic_recording(n_frames=150, fps=30.0, seed=11)
    rec.normalized[70:74] = float("nan")
    rec.world[70:74] = float("nan")
    rec.visibility[70:74] = float("nan")
    return rec


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One server subprocess for the tests that do not restart it; two tenants' keys."""
    tmp = tmp_path_factory.mktemp("svc")
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b"), "A2": make_key(db_url, "tenant-a")}
    srv = ServerProcess(
        db_url,
        env={
            "PHYSIOPOSE_MAX_FRAME_RATE": "5000",
            "PHYSIOPOSE_MAX_STREAMS_PER_KEY": "3",
            "PHYSIOPOSE_STORE_EVERY": "20",
            # the security tests send many bad keys on purpose (the limit has its own test)
            "PHYSIOPOSE_AUTH_FAILURES_PER_MINUTE": "1000",
        },
        log_path=tmp / "server.log",
    ).start()
    srv.keys = keys
    try:
        yield srv
    finally:
        srv.stop()
