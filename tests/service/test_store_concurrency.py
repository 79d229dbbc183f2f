"""Streams that store their participants at the same moment store them one at a time (SQLite), not in a thread
each: 30 concurrent stores in 30 threads fought a worker's event loop for the interpreter lock for 20-40 ms every
second (issue 11). The real app through FastAPI's test client, on a real SQLite file."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("httpx")

from fastapi.testclient import TestClient  # noqa: E402

from physiopose.service.app import create_app  # noqa: E402
from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.synthetic import synthetic_recording  # noqa: E402

N_STREAMS = 6
STORE_EVERY = 4


class CountingStores:
    """Wraps ``Storage.store_learnt``: counts the calls and the most that ran at once (each held 30 ms)."""

    def __init__(self, store_learnt):
        self.inner = store_learnt
        self.lock = threading.Lock()
        self.running = self.most = self.calls = 0

    def __call__(self, *args, **kwargs):
        with self.lock:
            self.running += 1
            self.calls += 1
            self.most = max(self.most, self.running)
        try:
            time.sleep(0.03)  # a slow store: concurrent ones overlap for sure
            return self.inner(*args, **kwargs)
        finally:
            with self.lock:
                self.running -= 1


def test_simultaneous_stores_of_many_streams_run_one_at_a_time(tmp_path):
    db_url = f"sqlite:///{tmp_path / 'service.sqlite3'}"
    app = create_app(db_url, warmup=False, store_every=STORE_EVERY, max_frame_rate=5000.0)
    storage = Storage(db_url)
    key = create_api_key(storage, "clinic")
    storage.close()
    rec = synthetic_recording(n_frames=STORE_EVERY, fps=30.0, seed=2)
    frames = [
        json.dumps(
            {
                "type": "frame",
                "seq": t,
                "normalized": rec.normalized[t, :, :2].tolist(),
                "world": rec.world[t].tolist(),
                "visibility": rec.visibility[t].tolist(),
            }
        )
        for t in range(STORE_EVERY)
    ]
    with TestClient(app) as client, contextlib.ExitStack() as stack:
        counter = CountingStores(app.state.ctx.storage.store_learnt)
        app.state.ctx.storage.store_learnt = counter
        sockets = [stack.enter_context(client.websocket_connect(f"/v1/stream?api_key={key}")) for _ in range(N_STREAMS)]
        for i, ws in enumerate(sockets):
            ws.send_text(json.dumps({"type": "start", "fps": 30.0, "participant_id": f"p{i}"}))
            assert json.loads(ws.receive_text())["type"] == "started"
        for text in frames:  # every stream reaches frame STORE_EVERY, and schedules its store, at the same time
            for ws in sockets:
                ws.send_text(text)
            for ws in sockets:
                assert json.loads(ws.receive_text())["type"] == "result"
        for ws in sockets:
            ws.send_text('{"type": "end"}')
            ended = json.loads(ws.receive_text())
            assert ended["type"] == "ended" and ended["stored"] is True
    # the session starts' stores and the STORE_EVERY-frame stores of all six streams
    assert counter.calls == 2 * N_STREAMS
    assert counter.most == 1
