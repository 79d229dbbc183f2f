"""Starting ``physiopose serve`` for the balancing and memory tests: real processes, real sockets."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from service_helpers import ServerProcess, free_port


def listening_sockets(port: int) -> int:
    """Number of TCP sockets in state LISTEN on ``port`` (IPv4, /proc/net/tcp)."""
    n = 0
    with open("/proc/net/tcp") as fh:
        next(fh)
        for line in fh:
            fields = line.split()
            if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A":
                n += 1
    return n


def wait_listening(port: int, n: int, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while listening_sockets(port) < n:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise AssertionError(f"fewer than {n} listening sockets on port {port} after {timeout} s")
        time.sleep(0.2)


def start_server(tmp: Path, workers: int, env: dict | None = None, args: tuple[str, ...] = ()) -> ServerProcess:
    """``physiopose serve --workers N`` on ``tmp/service.sqlite3``, returned once the server listens (by default
    once every worker is ready to take connections from the supervisor; with ``--balance reuseport``, once every
    worker listens on its own socket, after its warm-up).

    Not ``ServerProcess.start``: workers warming up the engine on a loaded machine can take longer than its 60 s,
    and a server that is not ready yet must still be stopped.
    """
    srv = ServerProcess(f"sqlite:///{tmp / 'service.sqlite3'}", workers=workers, env=env or {})
    srv.port = free_port()
    environ = {**os.environ, **srv.env}
    environ.pop("PROMETHEUS_MULTIPROC_DIR", None)
    with open(tmp / "server.log", "a") as log:
        srv.proc = subprocess.Popen(
            [sys.executable, "-m", "physiopose.service", "serve", "--port", str(srv.port), "--db", srv.db_url]
            + ["--workers", str(workers), "--log-level", "warning", *args],
            env=environ,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    try:
        # reuseport: one socket per worker, each listening after its warm-up; least-loaded (the default): the
        # supervisor's socket, listening once every worker is ready; shared: uvicorn's one socket
        wait_listening(srv.port, workers if "reuseport" in args else 1, proc=srv.proc)
    except BaseException:
        srv.stop()
        raise
    return srv
