"""Issue 22, item 5: the memory of legitimate maximum-size ``POST /v1/refine`` jobs.

A job is priced from its frames and rows before it starts (not from the bytes uploaded), refined and encoded a chunk
of frames at a time into files that the response streams, and queued when the server's running jobs leave too
little of ``refine_memory_bytes`` (503 with ``Retry-After`` after ``refine_queue_timeout_s``). The memory itself is
measured by ``benchmarks/abuse_service.py``; these tests check the mechanisms.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")

from fastapi.testclient import TestClient  # noqa: E402

import physiopose  # noqa: E402
from physiopose import io as pio  # noqa: E402
from physiopose.service import budget, job, response  # noqa: E402
from physiopose.service.uploads import iter_result  # noqa: E402

MiB = 1024 * 1024


def _tiled(rec, n: int, gaps: bool = True) -> pio.LandmarkSequence:
    reps = -(-n // rec.normalized.shape[0])
    normalized = np.tile(rec.normalized, (reps, 1, 1))[:n].copy()
    world = np.tile(rec.world, (reps, 1, 1))[:n].copy()
    visibility = np.tile(rec.visibility, (reps, 1))[:n].copy()
    if gaps:  # frames without a person: the stream restarts after them
        for t in (0, 41, 42, 300):
            if t < n:
                normalized[t] = np.nan
                world[t] = np.nan
    return pio.LandmarkSequence(
        time_s=np.arange(n) / rec.fps, normalized=normalized, world=world, visibility=visibility, fps=rec.fps
    )


@pytest.mark.parametrize("chunk", [37, 256, 5000])
def test_chunked_refinement_gives_the_whole_sequence_response_byte_for_byte(tmp_path, svc_recording, chunk):
    """The service refines with one Refiner a chunk at a time; the engine is causal, so the response is exactly
    that of refine_sequence on the whole recording, whatever the chunks (gaps included, one at a chunk's edge)."""
    rec = svc_recording
    seq = _tiled(rec, 700)
    whole = physiopose.refine_sequence(seq.normalized, seq.world, seq.visibility, fps=rec.fps, camera=rec.camera)
    expected = b"".join(iter_result(whole, seq.time_s))
    spool = response.ResponseSpool(tmp_path)
    camera, learnt = job.refine_in_chunks(
        seq, rec.fps, rec.camera, None, None, physiopose.RefinementConfig(), spool, chunk_frames=chunk
    )
    head = {"n_frames": 700, "fps": float(rec.fps), "camera": camera.to_dict()}
    parts = spool.parts(head, learnt.to_dict())
    assert response.join_parts(parts) == expected
    assert response.parts_size(parts) == len(expected)
    assert learnt.to_dict() == whole.bone_ratios.to_dict()


def test_chunked_refinement_estimates_the_camera_as_refine_sequence_does(tmp_path, svc_recording):
    rec = svc_recording
    seq = _tiled(rec, 200)
    whole = physiopose.refine_sequence(seq.normalized, seq.world, seq.visibility, fps=rec.fps)
    spool = response.ResponseSpool(tmp_path)
    camera, learnt = job.refine_in_chunks(
        seq, rec.fps, None, None, None, physiopose.RefinementConfig(), spool, chunk_frames=64
    )
    parts = spool.parts({"n_frames": 200, "fps": float(rec.fps), "camera": camera.to_dict()}, learnt.to_dict())
    assert response.join_parts(parts) == b"".join(iter_result(whole, seq.time_s))


def _spec(max_frames: int = 36_000) -> dict:
    return {
        "max_frames": max_frames,
        "prior": "default",
        "fps": None,
        "height_m": None,
        "camera": None,
        "query_camera": {},
        "state": None,
    }


def test_a_job_holds_one_chunk_of_results_at_a_time(tmp_path, svc_recording, monkeypatch):
    """Before: compute() refined the whole recording into (T, 33, 3) arrays (and, in the worker, encoded the
    response as a list of pieces in memory). Now every output array the engine writes has at most a chunk of
    frames, and the response is files on disk."""
    from physiopose.engine.pipeline import Refiner

    rec = svc_recording
    path = pio.write_landmarks(tmp_path / "up.parquet", _tiled(rec, 1500))
    seen: list[int] = []
    real_run = Refiner.run

    def spy(self, normalized, world, visibility, detected, out):
        base = out[0].base if out[0].base is not None else out[0]
        seen.append(base.shape[0])
        return real_run(self, normalized, world, visibility, detected, out)

    monkeypatch.setattr(Refiner, "run", spy)
    work = tmp_path / "job"
    work.mkdir()
    parts, n_frames, _state = job.compute(path, ".parquet", _spec(), work, chunk_frames=400)
    assert n_frames == 1500
    assert seen and max(seen) <= 400, seen
    files = [p for p in parts if isinstance(p, Path)]
    assert files and all(p.parent == work / "response" for p in files)
    body = json.loads(response.join_parts(parts) + b',"participant_id":null,"stored":false}')
    assert len(body["world"]) == 1500 and len(body["angles"]["left_knee_flexion"]) == 1500


def _write_table(path: Path, seq: pio.LandmarkSequence, compression: str) -> Path:
    import pyarrow.parquet as pq

    src = pio.write_landmarks(path.with_suffix(".tmp.parquet"), seq)
    pq.write_table(pq.read_table(src), path, compression=compression)
    return path


def test_a_job_is_priced_by_its_frames_and_rows_not_its_bytes(tmp_path, svc_recording):
    """The same 6,000 frames as an uncompressed and a zstd Parquet file: bytes differ, prices do not; a longer
    recording costs more; the price counts the child's base, the reader's rows and the frames."""
    rec = svc_recording
    seq = _tiled(rec, 6000, gaps=False)
    plain = _write_table(tmp_path / "plain.parquet", seq, "none")
    small = _write_table(tmp_path / "small.parquet", seq, "zstd")
    assert small.stat().st_size < 0.8 * plain.stat().st_size
    a = budget.job_cost(plain, ".parquet", 36_000)
    b = budget.job_cost(small, ".parquet", 36_000)
    assert a == b
    rows = 6000 * 2 * 33
    assert a.read_bytes == rows * budget.READ_BYTES_PER_ROW and a.frames == min(36_000, rows)
    assert a.bytes == budget.CHILD_BASE_BYTES + a.read_bytes + a.frames * budget.BYTES_PER_FRAME
    shorter = budget.job_cost(
        _write_table(tmp_path / "short.parquet", _tiled(rec, 300, False), "zstd"), ".parquet", 36_000
    )
    assert shorter.bytes < a.bytes
    csv = pio.write_landmarks(tmp_path / "t.csv", _tiled(rec, 300, False))
    c = budget.job_cost(csv, ".csv", 36_000)
    assert c.read_bytes == 300 * 2 * 33 * budget.READ_BYTES_PER_ROW
    js = pio.write_landmarks_json(tmp_path / "t.json", _tiled(rec, 300, False))
    j = budget.job_cost(js, ".json", 36_000, json_estimate=12345)
    assert j.read_bytes == 12345 and 300 <= j.frames <= 36_000


def test_ledgers_admit_what_fits_and_forget_dead_processes(tmp_path):
    for make in (lambda: budget.LocalLedger(), lambda: budget.FileLedger(tmp_path / "ledger.json")):
        first, second = make(), make()
        if isinstance(first, budget.LocalLedger):
            second = first  # one process's ledger
        assert first.try_reserve("a", 600, 1000)
        assert not second.try_reserve("b", 600, 1000)  # the other worker sees the first job
        assert second.try_reserve("c", 400, 1000)
        assert first.reserved() == 1000
        first.release("a")
        assert second.try_reserve("b", 600, 1000)
        second.release("b")
        second.release("c")
        second.release("never-there")
        assert first.reserved() == 0
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "ledger.json").write_text(json.dumps({"crashed-job": [dead.pid, 900]}))
    assert budget.FileLedger(tmp_path / "ledger.json").try_reserve("new", 900, 1000)  # a killed worker's job is gone
    (tmp_path / "ledger.json").write_text("{not json")
    assert budget.FileLedger(tmp_path / "ledger.json").reserved() == 0


def _app(tmp_path, **limits):
    from physiopose.service.app import create_app
    from physiopose.service.auth import create_api_key
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    db_url = f"sqlite:///{tmp_path / 'svc.sqlite3'}"
    upgrade(db_url)
    st = Storage(db_url)
    key = create_api_key(st, "t")
    st.close()
    return create_app(db_url, warmup=False, refine_in_child_bytes=0, **limits), key


def _post(client, key: str, body: bytes):
    return client.post(
        "/v1/refine",
        content=body,
        headers={"Authorization": f"Bearer {key}", "Content-Type": "application/vnd.apache.parquet"},
    )


def test_a_job_beyond_the_whole_budget_is_refused_before_it_starts(tmp_path, svc_recording, monkeypatch):
    calls = []
    monkeypatch.setattr(job, "compute", lambda *a, **k: calls.append(a))
    body = pio.write_landmarks(tmp_path / "u.parquet", _tiled(svc_recording, 300, False)).read_bytes()
    app, key = _app(tmp_path, refine_memory_bytes=20 * MiB)
    with TestClient(app) as c:
        r = _post(c, key, body)
    assert r.status_code == 413, r.text
    assert "MiB" in r.json()["detail"] and "refine memory of 20 MiB" in r.json()["detail"]
    assert not calls  # refused before anything was parsed


def test_a_job_waits_for_memory_then_gets_503_with_retry_after(tmp_path, svc_recording):
    """Other jobs (of any worker: the shared ledger) take the budget; the job waits refine_queue_timeout_s (0 here)
    and is answered 503 with Retry-After, its memory never reserved; once the budget is free it runs."""
    body = pio.write_landmarks(tmp_path / "u.parquet", _tiled(svc_recording, 300, False)).read_bytes()
    app, key = _app(tmp_path, refine_memory_bytes=1024 * MiB, refine_queue_timeout_s=0)
    ctx = app.state.ctx
    with TestClient(app) as c:
        assert ctx.ledger.try_reserve("another-workers-job", 1000 * MiB, 1024 * MiB)
        r = _post(c, key, body)
        assert r.status_code == 503, r.text
        assert int(r.headers["retry-after"]) > 0 and "refine memory" in r.json()["detail"]
        assert ctx.ledger.reserved() == 1000 * MiB
        ctx.ledger.release("another-workers-job")
        r = _post(c, key, body)
        assert r.status_code == 200, r.text
        assert r.json()["n_frames"] == 300
        assert ctx.ledger.reserved() == 0  # given back when the job ended


class _BusyThenFree(budget.LocalLedger):
    """A ledger that refuses the first ``busy`` reservations (other workers' jobs finishing meanwhile)."""

    def __init__(self, busy: int):
        super().__init__()
        self.busy = busy
        self.tries = 0
        self.admitted: list[int] = []

    def try_reserve(self, job_id, nbytes, budget_bytes):
        self.tries += 1
        if self.tries <= self.busy:
            return False
        self.admitted.append(nbytes)
        return super().try_reserve(job_id, nbytes, budget_bytes)


def test_a_waiting_job_runs_when_memory_frees_up(tmp_path, svc_recording, monkeypatch):
    from physiopose.service.routers import refine as refine_router

    monkeypatch.setattr(refine_router, "_ADMIT_POLL_S", 0.0)
    body = pio.write_landmarks(tmp_path / "u.parquet", _tiled(svc_recording, 300, False)).read_bytes()
    app, key = _app(tmp_path, refine_queue_timeout_s=3600)
    app.state.ctx.ledger = ledger = _BusyThenFree(3)
    with TestClient(app) as c:
        r = _post(c, key, body)
    assert r.status_code == 200, r.text
    assert ledger.tries == 4 and len(ledger.admitted) == 1
    price = budget.job_cost(tmp_path / "u.parquet", ".parquet", 36_000)
    assert ledger.admitted[0] == price.bytes - budget.CHILD_BASE_BYTES  # run in the worker: no child's base
    assert ledger.reserved() == 0
