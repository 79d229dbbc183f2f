"""Helpers for the service tests: real servers (uvicorn subprocesses, or uvicorn in a thread), real SQLite files."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("websockets")
pytest.importorskip("httpx")

import httpx  # noqa: E402

from physiopose.service.auth import create_api_key  # noqa: E402
from physiopose.service.db import Storage  # noqa: E402
from physiopose.service.migrate import upgrade  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str, timeout: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            raise RuntimeError(f"server exited with {proc.returncode}:\n{out}")
        try:
            if httpx.get(url + "/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server at {url} did not become healthy in {timeout} s")


@dataclass
class ServerProcess:
    """``python -m physiopose.service serve`` in a subprocess (the way ``physiopose serve`` runs it)."""

    db_url: str
    env: dict[str, str] = field(default_factory=dict)
    workers: int = 1
    port: int = 0
    proc: subprocess.Popen | None = None
    log_path: Path | None = None
    log_level: str = "warning"
    memory_limit: int | None = None
    """Address-space limit (bytes, RLIMIT_AS) of the server process: an allocation beyond fails instead of
    growing the process until the kernel kills something."""

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> ServerProcess:
        self.port = free_port()
        env = dict(os.environ)
        env.update(self.env)
        env.pop("PROMETHEUS_MULTIPROC_DIR", None)
        log = open(self.log_path, "a") if self.log_path else subprocess.DEVNULL
        limit = self.memory_limit

        def set_limit() -> None:
            if limit is not None:
                import resource

                resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "physiopose.service",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--db",
                self.db_url,
                "--workers",
                str(self.workers),
                "--log-level",
                self.log_level,
            ],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            text=True,
            preexec_fn=set_limit,
        )
        wait_healthy(self.url, proc=self.proc)
        return self

    def peak_rss(self) -> int:
        """Peak resident memory of the server process so far (bytes; VmHWM, one worker = one process)."""
        with open(f"/proc/{self.proc.pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
        raise RuntimeError("no VmHWM")

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


class ThreadServer:
    """``create_app`` served by ``uvicorn.Server`` in a thread of the test process (for limit settings)."""

    def __init__(self, db_url: str, **limits):
        import uvicorn

        from physiopose.service.app import create_app

        self.port = free_port()
        self.app = create_app(db_url, **limits)
        from physiopose.service.hardening import HeaderTimeoutProtocol

        self.server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                host="127.0.0.1",
                port=self.port,
                log_level="warning",
                ws_max_size=4 * 1024 * 1024,
                http=HeaderTimeoutProtocol,
            )
        )
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> ThreadServer:
        self.thread.start()
        wait_healthy(self.url)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(20)


def make_key(db_url: str, tenant: str) -> str:
    upgrade(db_url)
    storage = Storage(db_url)
    try:
        return create_api_key(storage, tenant)
    finally:
        storage.close()


def stream_synthetic(
    client,
    key: str,
    n_frames: int,
    *,
    record: bool = True,
    gap: int | None = None,
    seed: int = 3,
    start: dict | None = None,
) -> tuple[dict, list[dict], dict]:
    """Stream ``n_frames`` frames of a synthetic person through an in-process app's WebSocket (FastAPI's
    ``TestClient``), frame ``gap`` without a person, with ``?record=1`` when ``record``; ``start`` replaces the
    start message's fields after ``type``. Returns (started, results, ended)."""
    import json

    from physiopose.synthetic import synthetic_recording

    rec = synthetic_recording(n_frames=n_frames, fps=30.0, seed=seed)
    query = f"api_key={key}" + ("&record=1" if record else "")
    first = {"fps": 30.0, "camera": {"width": 640, "height": 480}} if start is None else start
    results = []
    with client.websocket_connect(f"/v1/stream?{query}") as ws:
        ws.send_text(json.dumps({"type": "start", **first}))
        started = json.loads(ws.receive_text())
        for t in range(n_frames):
            frame: dict = {"type": "frame", "seq": t, "timestamp_s": t / 30.0}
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
        ended = json.loads(ws.receive_text())
        assert ended["type"] == "ended", ended
    return started, results, ended
