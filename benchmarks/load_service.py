"""Load test of the physiopose service: N concurrent 30 frames/s WebSocket streams against a local server.

Starts ``python -m physiopose.service serve --workers W`` (the same as ``physiopose serve``) on a free port with a
fresh SQLite file, opens N streams (each a different participant, staggered start, frames sent on a fixed 30 Hz
schedule), and reports per run: frames/s answered, round-trip latency p50/p99/max (send -> result received),
errors, frames lost (sent but never answered), the server's resident memory growth per stream, the CPU (cores) used
by the server, by this load generator and by every other process on the machine meanwhile, the server CPU per frame,
the 1-minute load average, and how the streams were split between the worker processes (each stream's handshake
names its worker, header ``x-physiopose-worker``).

Stream ``i`` plays the recording from frame ``97·i`` on (``--lockstep``: all from frame 0, as before 2026-12-22).
The load generator runs on the same machine and takes CPU from the server: its own CPU use is reported too (it
parses results with orjson and freezes its start-up objects out of the garbage collector's sight, so that neither
its parsing nor a collection of its own adds to the latencies it measures).

    python benchmarks/load_service.py                       # 20 streams, 20 s, 2 workers
    python benchmarks/load_service.py --sweep 20,40,60,80 --duration 15
    python benchmarks/load_service.py --idle 100            # memory of 100 idle streams (start, 3 frames, silence)
    python benchmarks/load_service.py --streams 60 --profile /tmp/prof   # py-spy profile of each worker meanwhile
    python benchmarks/load_service.py --server-args "--balance shared"   # the old single shared socket
    python benchmarks/load_service.py --server-args "--balance reuseport"   # the kernel's hash (before issue 23)
    python benchmarks/load_service.py --streams 60 --timeline           # p99 per half second: stalls or load?
    python benchmarks/load_service.py --streams 60 --lockstep           # all streams play the same frame at once
    python benchmarks/load_service.py --protocol binary                 # the binary frame format (float32)
    python benchmarks/load_service.py --protocol binary --batch 3       # 3 frames per message (10 messages/s)
    python benchmarks/load_service.py --server-args "--ws websockets"   # another uvicorn WebSocket implementation

With ``--batch B`` a stream sends a message of B frames every B/30 s; each frame's latency is its message's round
trip (the B-1 frame periods a frame waited in the client's buffer are the client's choice and not counted).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import gc
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson

WORKER_HEADER = "x-physiopose-worker"
COMPRESSION: str | None = None
"""permessage-deflate on the load's connections (``--deflate``, as browsers negotiate it) or None."""
LOCKSTEP = False
"""Every stream plays the same frame of the recording at the same moment (``--lockstep``; before 2026-12-22 the only
way). By default stream ``i`` starts ``STREAM_OFFSET·i`` frames into it: 60 people do not make the same movement in
the same instant, and in lockstep the frames that need the most solver iterations (up to 3x the mean) hit every
stream of a worker together."""
STREAM_OFFSET = 97
"""Frames between the starting points of consecutive streams in the 300-frame recording (prime to 300: all
starting points differ)."""
PROTOCOL = "json"
"""``json`` (text messages) or ``binary`` (the binary frame format, float32, offered by servers since issue 23)."""
BATCH = 1
"""Frames per message (``--batch``; binary only)."""


def run_async(coro: Any) -> Any:
    """``asyncio.run`` on uvloop when it is installed (it comes with uvicorn[standard]): the load generator's own
    event loop overhead is part of the round trip it measures."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    """Child processes of ``pid``, of all its threads (a child started from a worker thread is listed under that
    thread's task only)."""
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except (FileNotFoundError, ProcessLookupError):
        return out
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children") as fh:
                out.extend(int(c) for c in fh.read().split())
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


def tree_pids(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.append(p)
        todo.extend(_children(p))
    return seen


def rss_bytes(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0


def cpu_seconds(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def tree_rss_bytes(pid: int) -> int:
    """Resident memory of a process and all its descendants (Linux /proc)."""
    return sum(rss_bytes(p) for p in tree_pids(pid))


def tree_cpu_seconds(pid: int) -> float:
    return sum(cpu_seconds(p) for p in tree_pids(pid))


def busy_cpu_seconds() -> float:
    """CPU time the whole machine has spent busy (all processes), from /proc/stat."""
    with open("/proc/stat") as fh:
        f = [int(v) for v in fh.readline().split()[1:]]
    return (f[0] + f[1] + f[2] + f[5] + f[6] + f[7]) / os.sysconf("SC_CLK_TCK")


def start_server(db_url: str, workers: int, port: int, log_path: Path, extra: list[str] = ()) -> subprocess.Popen:
    """The server, once it answers and all its workers listen (stopped again if it does not get there)."""
    env = dict(os.environ)
    env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    log = open(log_path, "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "physiopose.service",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--db",
            db_url,
            "--workers",
            str(workers),
            "--log-level",
            "warning",
            "--max-streams-per-key",
            "10000",
            *extra,
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        joined = " ".join(extra)
        listeners = 0 if "--balance shared" in joined else (workers if "--balance reuseport" in joined else 1)
        _wait_ready(proc, port, workers, log_path, listeners)
    except BaseException:
        stop_server(proc)
        raise
    return proc


def _listening(port: int) -> int:
    """TCP sockets listening on ``port`` (IPv4; with ``--balance reuseport``, one per worker that is ready)."""
    n = 0
    with open("/proc/net/tcp") as fh:
        next(fh)
        for line in fh:
            fields = line.split()
            n += int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A"
    return n


def _wait_ready(proc: subprocess.Popen, port: int, workers: int, log_path: Path, listeners: int) -> None:
    """Until the server answers and is ready: ``listeners`` listening sockets (one per worker with
    ``--balance reuseport``; the supervisor's one with ``least-loaded``, which listens once every worker is ready),
    or for a shared socket (``listeners`` 0: workers listen as they become ready) a few answers and 2 s."""
    import httpx

    deadline = time.monotonic() + 300
    healthy = 0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited ({proc.returncode}); see {log_path}")
        ready = _listening(port) >= listeners if listeners else True
        if ready:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                    healthy += 1
            except httpx.HTTPError:
                pass
        if healthy and (listeners or healthy >= 3):
            time.sleep(0.5 if listeners else 2.0)
            return
        time.sleep(0.2)
    raise RuntimeError("server did not start")


def stop_server(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


class BinaryFrames:
    """The recording's frames as the binary format's float32 field bytes, joined into a batch message at send time
    (physiopose.service.wire: header, seq, timestamp_s, then normalized, world and visibility of every frame)."""

    def __init__(self, rec: Any):
        from physiopose.service import wire

        self.wire = wire
        n = rec.normalized[:, :, :2].astype("<f4")
        w = rec.world.astype("<f4")
        v = rec.visibility.astype("<f4")
        self.fields = [[a[t].tobytes() for t in range(a.shape[0])] for a in (n, w, v)]
        self.nan_ts = np.full(64, np.nan).tobytes()

    def __len__(self) -> int:
        return len(self.fields[0])

    def message(self, frames: list[int], first_seq: int) -> bytes:
        k = len(frames)
        parts = [self.wire.HEADER.pack(self.wire.FRAME_MAGIC, 4, 0, k)]
        parts.append(np.arange(first_seq, first_seq + k, dtype="<i8").tobytes())
        parts.append(self.nan_ts[: 8 * k])
        for field in self.fields:
            parts.extend(field[t] for t in frames)
        return b"".join(parts)


def encode_frames(n_frames: int, fps: float) -> tuple[list[str], dict, BinaryFrames | None]:
    from physiopose.synthetic import synthetic_recording

    rec = synthetic_recording(n_frames=n_frames, fps=fps, seed=5)
    msgs = []
    for t in range(n_frames):
        msgs.append(
            json.dumps(
                {
                    "type": "frame",
                    "seq": 0,
                    "normalized": rec.normalized[t, :, :2].tolist(),
                    "world": rec.world[t].tolist(),
                    "visibility": rec.visibility[t].tolist(),
                }
            )
        )
    try:
        binary: BinaryFrames | None = BinaryFrames(rec)
    except ImportError:  # a physiopose without the binary format (before issue 23): JSON only
        binary = None
    return msgs, rec.camera.to_dict(), binary


async def _connect(url: str, key: str):
    import websockets

    return await websockets.connect(
        url,
        additional_headers={"Authorization": f"Bearer {key}"},
        max_size=2**22,
        compression=COMPRESSION,
        open_timeout=120,
    )


async def _receive_results(ws: Any, i: int, worker: str, sent: dict[int, float], t_measure: float, stats: dict):
    """Match the stream's results (JSON or binary) to their send times until the server says ``ended``."""
    lat, sent_at, served_by = stats["latency"], stats["sent_at"], stats["served_by"]

    def answered(seqs: list[int], now: float) -> None:
        for seq in seqs:
            t0 = sent.pop(seq, None)
            if t0 is not None and t0 >= t_measure:
                lat.append(now - t0)
                sent_at.append(t0)
                served_by.append(worker)
                stats["answered"] += 1

    async for raw in ws:
        now = time.perf_counter()
        if isinstance(raw, bytes):  # a binary results message: header (count at bytes 6-7), frame, seq arrays
            count = int.from_bytes(raw[6:8], "little")
            answered(np.frombuffer(raw, "<i8", count, 8 + 8 * count).tolist(), now)
            continue
        d = orjson.loads(raw)
        kind = d.get("type")
        if kind == "result":
            answered([d["seq"]], now)
        elif kind == "error":
            stats["errors"].append(f"stream {i}: {d.get('code')}: {d.get('message')}")
        elif kind == "ended":
            return


async def _send_frames(
    ws: Any, i: int, msgs: list[str], fps: float, t_start: float, t_end: float, t_measure: float, stats: dict, sent
) -> None:
    """Frames on a fixed schedule (a batch of ``BATCH`` goes out when its last frame is due) until ``t_end``."""
    period = 1.0 / fps
    k = 0
    prefix_len = len('{"type": "frame", "seq": 0')
    offset = 0 if LOCKSTEP else STREAM_OFFSET * i
    binary: BinaryFrames | None = stats["binary"] if PROTOCOL == "binary" else None
    batch = BATCH if binary is not None else 1
    while True:
        target = t_start + (k + batch - 1) * period
        if target >= t_end:
            break
        delay = target - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        if binary is not None:
            msg: str | bytes = binary.message([(k + j + offset) % len(binary) for j in range(batch)], k)
        else:
            msg = msgs[(k + offset) % len(msgs)]
            msg = f'{{"type": "frame", "seq": {k:d}' + msg[prefix_len:]
        now = time.perf_counter()
        for j in range(batch):
            sent[k + j] = now
        if now >= t_measure:
            stats["sent"] += batch
        await ws.send(msg)
        k += batch


async def run_stream(
    i: int,
    url: str,
    key: str,
    msgs: list[str],
    camera: dict,
    fps: float,
    t_start: float,
    t_end: float,
    t_measure: float,
    stats: dict,
) -> None:
    sent: dict[int, float] = {}
    try:
        ws = await _connect(url, key)
        async with ws:
            worker = ws.response.headers.get(WORKER_HEADER, "?")
            stats["workers"][worker] += 1
            await ws.send(json.dumps({"type": "start", "fps": fps, "camera": camera, "participant_id": f"load-{i}"}))
            started = orjson.loads(await ws.recv())
            if started.get("type") != "started":
                stats["errors"].append(f"stream {i}: {started}")
                return
            if PROTOCOL == "binary" and not started.get("binary"):
                stats["errors"].append(f"stream {i}: the server does not offer the binary format")
                return
            stats["open"] += 1
            rtask = asyncio.create_task(_receive_results(ws, i, worker, sent, t_measure, stats))
            await _send_frames(ws, i, msgs, fps, t_start, t_end, t_measure, stats, sent)
            await asyncio.sleep(0.5)  # let the last results arrive
            stats["lost"] += sum(1 for t0 in sent.values() if t0 >= t_measure)
            await ws.send('{"type": "end"}')
            try:
                await asyncio.wait_for(rtask, 10)
            except TimeoutError:
                stats["errors"].append(f"stream {i}: no 'ended' after end")
    except Exception as exc:  # noqa: BLE001
        stats["errors"].append(f"stream {i}: {type(exc).__name__}: {exc}")


def _is_worker(pid: int) -> bool:
    """A uvicorn worker process (not multiprocessing's resource tracker, not a refine child)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return b"spawn_main" in fh.read()
    except (FileNotFoundError, ProcessLookupError):
        return False


class CpuWindow:
    """CPU seconds of the server's processes, of this process and of the whole machine over a window."""

    def __init__(self, server_pid: int):
        self.server_pid = server_pid
        self.workers = [p for p in tree_pids(server_pid) if p != server_pid and _is_worker(p)]
        self.t0 = time.perf_counter()
        self.server0 = tree_cpu_seconds(server_pid)
        self.per_worker0 = {p: cpu_seconds(p) for p in self.workers}
        self.client0 = time.process_time()
        self.busy0 = busy_cpu_seconds()

    def close(self) -> dict:
        wall = time.perf_counter() - self.t0
        server = (tree_cpu_seconds(self.server_pid) - self.server0) / wall
        client = (time.process_time() - self.client0) / wall
        busy = (busy_cpu_seconds() - self.busy0) / wall
        return {
            "server_cpu": server,
            "worker_cpu": sorted(((cpu_seconds(p) - c) / wall for p, c in self.per_worker0.items()), reverse=True),
            "client_cpu": client,
            "other_cpu": max(0.0, busy - server - client),
            "load_avg": os.getloadavg()[0],
            "wall": wall,
        }


def _profile(pids: list[int], seconds: float, out_dir: Path | None) -> list[subprocess.Popen]:
    """py-spy on each worker for ``seconds`` (non-blocking sampling: the workers are never paused)."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if out_dir is None or not Path(spy).exists():
        return []
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        subprocess.Popen(
            [spy, "record", "--nonblocking", "-r", "200", "-d", str(int(seconds)), "-f", "raw"]
            + ["-p", str(pid), "-o", str(out_dir / f"worker-{pid}.txt")],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for pid in pids
    ]


async def run_load(
    url: str,
    key: str,
    n: int,
    duration: float,
    fps: float,
    warmup: float,
    server_pid: int,
    msgs: list[str],
    camera: dict,
    connect_interval: float = 0.0,
    profile_dir: Path | None = None,
    binary: BinaryFrames | None = None,
) -> dict:
    stats: dict = {
        "binary": binary,
        "latency": [],
        "sent_at": [],
        "served_by": [],
        "errors": [],
        "sent": 0,
        "answered": 0,
        "lost": 0,
        "open": 0,
    }
    stats["workers"] = collections.Counter()
    t0 = time.perf_counter() + 1.0 + n * connect_interval
    t_measure = t0 + warmup
    t_end = t_measure + duration
    rng = random.Random(n)
    # each stream's schedule starts at a random phase of its message period: independent clients (a batch of B
    # frames every B/30 s; phases only over 1/30 s would send every stream's batch within the same 33 ms)
    phase = (BATCH if PROTOCOL == "binary" else 1) / fps
    tasks = []
    for i in range(n):
        tasks.append(
            asyncio.create_task(
                run_stream(i, url, key, msgs, camera, fps, t0 + rng.uniform(0, phase), t_end, t_measure, stats)
            )
        )
        if connect_interval > 0:
            await asyncio.sleep(connect_interval)
    # memory and CPU while every stream is open
    await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
    window = CpuWindow(server_pid)
    spies = _profile(window.workers, duration * 0.8, profile_dir)
    await asyncio.sleep(duration / 2)
    stats["rss_open"] = tree_rss_bytes(server_pid)
    await asyncio.sleep(max(0.0, t_end - time.perf_counter()))
    stats.update(window.close())
    await asyncio.gather(*tasks)
    for spy in spies:
        spy.wait()
    stats["duration"] = duration
    return stats


async def idle_streams(url: str, key: str, n: int, msgs: list[str], camera: dict, server_pid: int) -> dict:
    """Server memory held by ``n`` idle streams: each started, three frames answered, then silent."""

    async def one(i: int) -> object:
        ws = await _connect(url, key)
        await ws.send(json.dumps({"type": "start", "fps": 30.0, "camera": camera, "participant_id": f"idle-{i}"}))
        await ws.recv()
        for t in range(3):
            await ws.send(msgs[t])
            await ws.recv()
        return ws

    gc.collect()
    before = tree_rss_bytes(server_pid)
    conns = []
    for i in range(n):  # one after the other: the memory of idle streams, not of a burst of handshakes
        conns.append(await one(i))
    await asyncio.sleep(2.0)
    after = tree_rss_bytes(server_pid)
    for ws in conns:
        await ws.close()
    return {
        "streams": n,
        "rss_before_mib": before / 2**20,
        "rss_after_mib": after / 2**20,
        "mib_per_idle_stream": (after - before) / 2**20 / n,
    }


_SPY_GROUPS = (
    ("engine (Refiner.step)", ("Refiner.step",)),
    ("JSON parse + validation", ("validate_json", "StreamSession._invalid")),
    ("arrays from the parsed lists, result dict", ("StreamSession._frame",)),
    ("JSON encode", ("to_json_list", "to_json_scalar", "_frame.<locals>", "orjson")),
    ("WebSocket send (framing, socket write)", ("StreamSession.send", "send_text", "SansIOProtocol.send")),
    ("WebSocket receive", ("data_received", "WebSocket.receive", "SansIOProtocol.receive")),
    ("other threads (database stores, heartbeat)", ("Thread._bootstrap",)),
)
_REST = "event loop, timeouts, the rest"


def _spy_group(frames: list[str]) -> str:
    """The group of the innermost frame of a stack that belongs to one (a stack is listed from its root)."""
    for f in reversed(frames):
        for name, marks in _SPY_GROUPS:
            if any(m in f for m in marks):
                return name
    return _REST


def summarize_profile(path: Path) -> list[tuple[str, float]]:
    """Shares of a worker's py-spy samples: the engine, JSON, WebSocket I/O, the database, the rest."""
    total = 0
    shares: collections.Counter = collections.Counter()
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        stack, n_text = line.rsplit(" ", 1)
        n = int(n_text)
        total += n
        shares[_spy_group([re.sub(r"\s*\(.*\)$", "", f) for f in stack.split(";")])] += n
    names = [name for name, _ in _SPY_GROUPS] + [_REST]
    return [(name, 100.0 * shares[name] / max(1, total)) for name in names]


def protocol_name() -> str:
    return PROTOCOL if PROTOCOL == "json" or BATCH == 1 else f"{PROTOCOL}x{BATCH}"


def _row(n: int, s: dict, fps: float, rss_idle: int) -> dict:
    lat = np.array(s["latency"]) * 1000 if s["latency"] else np.array([np.nan])
    frames_per_s = s["answered"] / s["duration"]
    return {
        "protocol": protocol_name(),
        "streams": n,
        "frames_per_s": frames_per_s,
        "expected": n * fps,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "errors": len(s["errors"]),
        "lost": s["lost"],
        "rss_idle_mib": rss_idle / 2**20,
        "rss_open_mib": s["rss_open"] / 2**20,
        "mib_per_stream": (s["rss_open"] - rss_idle) / 2**20 / max(1, n),
        "server_cpu_cores": s["server_cpu"],
        "worker_cpu_cores": s["worker_cpu"],
        "server_ms_cpu_per_frame": 1000.0 * s["server_cpu"] / frames_per_s if frames_per_s else float("nan"),
        "loadgen_cpu_cores": s["client_cpu"],
        "other_cpu_cores": s["other_cpu"],
        "load_avg_1min": s["load_avg"],
        "streams_per_worker": sorted(s["workers"].values(), reverse=True),
        "error_samples": s["errors"][:5],
    }


HEADER = (
    f"{'protocol':>9} {'streams':>7} {'frames/s':>9} {'expected':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
    f"{'errors':>6} {'lost':>5} {'MiB/stream':>10} {'srv CPU':>7} {'ms CPU/frame':>12} {'load gen':>8} {'others':>6} "
    f"{'load avg':>8}  split (workers' CPU)"
)


def timeline(s: dict, window_s: float = 0.5) -> str:
    """Round-trip p99 (ms) per ``window_s`` of send time, and how many frames took over 50 ms in it: whether a run's
    p99 comes from load spread over the run or from stalls (a periodic one found the stores' GIL contention). A
    second line per worker process tells a stall of one worker (its own queue) from one of the whole machine (all
    workers and this load generator at once)."""
    if not s["latency"]:
        return ""
    sent = np.array(s["sent_at"])
    lat = np.array(s["latency"]) * 1000
    by = np.array(s["served_by"])
    bins = ((sent - sent.min()) / window_s).astype(int)

    def line(mask: np.ndarray) -> str:
        parts = []
        for b in np.unique(bins[mask]):
            m = mask & (bins == b)
            slow = int((lat[m] > 50).sum())
            parts.append(f"{b * window_s:g}s:{np.percentile(lat[m], 99):.0f}" + (f"({slow}>50)" if slow else ""))
        return " ".join(parts)

    lines = [f"        p99 ms per {window_s:g} s (frames over 50 ms): " + line(np.ones(len(lat), dtype=bool))]
    for worker in sorted(set(by.tolist())):
        lines.append(f"        worker {worker}: " + line(by == worker))
    return "\n".join(lines)


def _print_row(row: dict) -> None:
    cpu = "/".join(f"{c:.2f}" for c in row["worker_cpu_cores"])
    split = "/".join(str(c) for c in row["streams_per_worker"])
    print(
        f"{row['protocol']:>9} {row['streams']:>7} {row['frames_per_s']:>9.1f} {row['expected']:>8.0f} "
        f"{row['p50_ms']:>7.1f} {row['p99_ms']:>7.1f} {row['max_ms']:>7.1f} {row['errors']:>6} {row['lost']:>5} "
        f"{row['mib_per_stream']:>10.2f} {row['server_cpu_cores']:>7.2f} {row['server_ms_cpu_per_frame']:>12.2f} "
        f"{row['loadgen_cpu_cores']:>8.2f} {row['other_cpu_cores']:>6.2f} {row['load_avg_1min']:>8.2f}  "
        f"{split} ({cpu})",
        flush=True,
    )
    for e in row["error_samples"][:3]:
        print(f"        error: {e}", flush=True)


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=20, help="concurrent streams (default 20)")
    ap.add_argument("--sweep", type=str, default=None, help="comma-separated stream counts, e.g. 10,20,30")
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds per run (default 20)")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds ignored at the start of a run")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--workers", type=int, default=2, help="server worker processes (default 2)")
    ap.add_argument(
        "--connect-interval",
        type=float,
        default=0.05,
        help="seconds between opening two streams (default 0.05; 0 = all at once)",
    )
    ap.add_argument("--idle", type=int, default=0, help="also measure the memory of this many idle streams")
    ap.add_argument(
        "--deflate", action="store_true", help="negotiate permessage-deflate, as browsers do (default: none)"
    )
    ap.add_argument("--profile", type=Path, default=None, help="py-spy each worker during each run, into this folder")
    ap.add_argument(
        "--server-args", type=str, default="", help="extra 'physiopose serve' arguments, e.g. '--balance shared'"
    )
    ap.add_argument(
        "--lockstep", action="store_true", help="every stream plays the same frame at the same moment (the old load)"
    )
    ap.add_argument(
        "--timeline", action="store_true", help="also print each run's p99 per half second (stalls vs load)"
    )
    ap.add_argument(
        "--protocol", choices=("json", "binary"), default="json", help="frame format of the streams (default json)"
    )
    ap.add_argument("--batch", type=int, default=1, help="frames per message (binary only; default 1)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    return ap.parse_args()


def main() -> None:
    global COMPRESSION, LOCKSTEP, PROTOCOL, BATCH
    args = _args()
    COMPRESSION = "deflate" if args.deflate else None
    LOCKSTEP = args.lockstep
    PROTOCOL = args.protocol
    BATCH = max(1, args.batch)
    if BATCH > 1 and PROTOCOL != "binary":
        raise SystemExit("--batch needs --protocol binary (a JSON message carries one frame)")
    counts = [int(x) for x in args.sweep.split(",")] if args.sweep else [args.streams]

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from physiopose.service.auth import create_api_key
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    msgs, camera, binary = encode_frames(300, args.fps)
    results: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="physiopose-load-") as tmp:
        db_url = f"sqlite:///{Path(tmp) / 'load.sqlite3'}"
        upgrade(db_url)
        storage = Storage(db_url)
        key = create_api_key(storage, "load")
        storage.close()
        gc.collect()
        gc.freeze()  # this process's imports out of the collector's sight: no full collection mid-measurement
        port = free_port()
        url = f"ws://127.0.0.1:{port}/v1/stream"
        proc = start_server(db_url, args.workers, port, Path(tmp) / "server.log", args.server_args.split())
        try:
            # a short warm-up load first, so one-time allocations (first frames, imports) are not counted per stream
            run_async(run_load(url, key, 2 * args.workers, 2.0, args.fps, 0.5, proc.pid, msgs, camera, binary=binary))
            time.sleep(1.0)
            rss_idle = tree_rss_bytes(proc.pid)
            print(
                f"server: {args.workers} worker(s) {args.server_args}; protocol {protocol_name()}"
                f"{' (permessage-deflate)' if args.deflate else ''}"
                f"{' (lockstep: every stream plays the same frame at once)' if args.lockstep else ''}"
                f", pid {proc.pid}, RSS {rss_idle / 2**20:.0f} MiB "
                f"with no stream open (all processes, after a warm-up); {os.cpu_count()} CPU cores; "
                f"load average {os.getloadavg()[0]:.2f}",
                flush=True,
            )
            if args.idle:
                idle = run_async(idle_streams(url, key, args.idle, msgs, camera, proc.pid))
                print(
                    f"{args.idle} idle streams (started, 3 frames, silent): server RSS {idle['rss_before_mib']:.1f} -> "
                    f"{idle['rss_after_mib']:.1f} MiB, {idle['mib_per_idle_stream']:.3f} MiB per idle stream "
                    f"(load average {os.getloadavg()[0]:.2f})",
                    flush=True,
                )
                results.append({"idle": idle})
                time.sleep(2.0)
                rss_idle = tree_rss_bytes(proc.pid)
            print(HEADER, flush=True)
            for n in counts:
                prof = args.profile / f"{n}-streams" if args.profile else None
                s = run_async(
                    run_load(
                        url,
                        key,
                        n,
                        args.duration,
                        args.fps,
                        args.warmup,
                        proc.pid,
                        msgs,
                        camera,
                        args.connect_interval,
                        prof,
                        binary,
                    )
                )
                row = _row(n, s, args.fps, rss_idle)
                results.append(row)
                _print_row(row)
                if args.timeline:
                    print(timeline(s), flush=True)
                if prof is not None:
                    for f in sorted(prof.glob("worker-*.txt")):
                        shares = ", ".join(f"{name} {pct:.0f} %" for name, pct in summarize_profile(f))
                        print(f"        py-spy {f.stem}: {shares}", flush=True)
                time.sleep(2.0)
        finally:
            stop_server(proc)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    runs = [r for r in results if "streams" in r]
    ok = [
        r
        for r in runs
        if r["errors"] == 0 and r["lost"] == 0 and r["p99_ms"] < 50 and r["frames_per_s"] >= 0.98 * r["expected"]
    ]
    if ok:
        print(
            f"largest load meeting p99 < 50 ms with no errors and nothing lost: {max(r['streams'] for r in ok)} "
            f"streams at {args.fps:g} frames/s"
        )
    elif runs:
        print("no run met p99 < 50 ms with no errors and nothing lost")


if __name__ == "__main__":
    main()
