"""Load test of the physiopose service: N concurrent 30 frames/s WebSocket streams against a local server.

Starts ``python -m physiopose.service serve --workers W`` (the same as ``physiopose serve``) on a free port with a
fresh SQLite file, opens N streams (each a different participant, staggered start, frames sent on a fixed 30 Hz
schedule), and reports per run: frames/s answered, round-trip latency p50/p99/max (send -> result received),
errors, and the server's resident memory (all its processes) before and with the streams open.

The load generator runs on the same machine and takes CPU from the server: its own CPU use is reported too.

    python benchmarks/load_service.py                       # 20 streams, 20 s, 2 workers
    python benchmarks/load_service.py --sweep 10,20,25,30,40 --duration 15
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    """Child processes of ``pid``, of all its threads (a child started from a worker thread is listed under that
    thread's task only)."""
    out: list[int] = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{task}/children") as fh:
                out.extend(int(c) for c in fh.read().split())
        except (FileNotFoundError, ProcessLookupError):
            continue
    return out


def tree_rss_bytes(pid: int) -> int:
    """Resident memory of a process and all its descendants (Linux /proc)."""
    total = 0
    todo = [pid]
    seen = set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            with open(f"/proc/{p}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
            todo.extend(_children(p))
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def tree_cpu_seconds(pid: int) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    todo, seen = [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            with open(f"/proc/{p}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
            todo.extend(_children(p))
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def start_server(db_url: str, workers: int, port: int, log_path: Path, extra: list[str] = ()) -> subprocess.Popen:
    import httpx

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
    deadline = time.monotonic() + 120
    healthy = 0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited ({proc.returncode}); see {log_path}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                healthy += 1
                if healthy >= 3:  # give every worker time to finish its startup warm-up
                    time.sleep(2.0 if workers > 1 else 0.2)
                    return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("server did not start")


def stop_server(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def encode_frames(n_frames: int, fps: float) -> tuple[list[str], dict]:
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
    return msgs, rec.camera.to_dict()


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
    import websockets

    sent: dict[int, float] = {}
    lat = stats["latency"]
    try:
        async with websockets.connect(
            url,
            additional_headers={"Authorization": f"Bearer {key}"},
            max_size=2**22,
            compression=None,
            open_timeout=60,
        ) as ws:
            await ws.send(json.dumps({"type": "start", "fps": fps, "camera": camera, "participant_id": f"load-{i}"}))
            started = json.loads(await ws.recv())
            if started.get("type") != "started":
                stats["errors"].append(f"stream {i}: {started}")
                return
            stats["open"] += 1

            async def receiver() -> None:
                async for raw in ws:
                    now = time.perf_counter()
                    d = json.loads(raw)
                    kind = d.get("type")
                    if kind == "result":
                        t0 = sent.pop(d["seq"], None)
                        if t0 is not None and t0 >= t_measure:
                            lat.append(now - t0)
                            stats["answered"] += 1
                    elif kind == "error":
                        stats["errors"].append(f"stream {i}: {d.get('code')}: {d.get('message')}")
                    elif kind == "ended":
                        return

            rtask = asyncio.create_task(receiver())
            period = 1.0 / fps
            k = 0
            prefix_len = len('{"type": "frame", "seq": 0')
            while True:
                target = t_start + k * period
                if target >= t_end:
                    break
                delay = target - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                msg = msgs[k % len(msgs)]
                msg = f'{{"type": "frame", "seq": {k:d}' + msg[prefix_len:]
                sent[k] = time.perf_counter()
                if sent[k] >= t_measure:
                    stats["sent"] += 1
                await ws.send(msg)
                k += 1
            await asyncio.sleep(0.5)  # let the last results arrive
            stats["lost"] += sum(1 for t0 in sent.values() if t0 >= t_measure)
            await ws.send('{"type": "end"}')
            try:
                await asyncio.wait_for(rtask, 10)
            except TimeoutError:
                stats["errors"].append(f"stream {i}: no 'ended' after end")
    except Exception as exc:  # noqa: BLE001
        stats["errors"].append(f"stream {i}: {type(exc).__name__}: {exc}")


def streams_per_worker(db_url: str) -> list[int]:
    """Open streams per worker process, from the service's own bookkeeping table."""
    from sqlalchemy import text

    from physiopose.service.db import make_engine

    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT worker_pid, COUNT(*) FROM active_streams GROUP BY worker_pid")).all()
    finally:
        engine.dispose()
    return sorted((int(c) for _, c in rows), reverse=True)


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
    db_url: str | None = None,
) -> dict:
    stats = {"latency": [], "errors": [], "sent": 0, "answered": 0, "lost": 0, "open": 0}
    t0 = time.perf_counter() + 1.0 + n * connect_interval
    t_measure = t0 + warmup
    t_end = t_measure + duration
    rng = random.Random(n)
    tasks = []
    for i in range(n):
        tasks.append(
            asyncio.create_task(
                run_stream(i, url, key, msgs, camera, fps, t0 + rng.uniform(0, 1 / fps), t_end, t_measure, stats)
            )
        )
        if connect_interval > 0:
            await asyncio.sleep(connect_interval)
    # memory and CPU while every stream is open
    await asyncio.sleep(max(0.0, t_measure - time.perf_counter()))
    cpu_srv0, cpu_cli0 = tree_cpu_seconds(server_pid), time.process_time()
    w0 = time.perf_counter()
    await asyncio.sleep(duration / 2)
    stats["rss_open"] = tree_rss_bytes(server_pid)
    stats["per_worker"] = streams_per_worker(db_url) if db_url else []
    await asyncio.sleep(max(0.0, t_end - time.perf_counter()))
    wall = time.perf_counter() - w0
    stats["server_cpu"] = (tree_cpu_seconds(server_pid) - cpu_srv0) / wall
    stats["client_cpu"] = (time.process_time() - cpu_cli0) / wall
    await asyncio.gather(*tasks)
    stats["duration"] = duration
    return stats


def main() -> None:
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
    ap.add_argument("--server-args", type=str, default="", help="extra 'physiopose serve' arguments, e.g. '--ws auto'")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    counts = [int(x) for x in args.sweep.split(",")] if args.sweep else [args.streams]

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from physiopose.service.auth import create_api_key
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    msgs, camera = encode_frames(300, args.fps)
    results = []
    with tempfile.TemporaryDirectory(prefix="physiopose-load-") as tmp:
        db_url = f"sqlite:///{Path(tmp) / 'load.sqlite3'}"
        upgrade(db_url)
        storage = Storage(db_url)
        key = create_api_key(storage, "load")
        storage.close()
        port = free_port()
        proc = start_server(db_url, args.workers, port, Path(tmp) / "server.log", args.server_args.split())
        try:
            # a short warm-up load first, so one-time allocations (first frames, imports) are not counted per stream
            asyncio.run(
                run_load(f"ws://127.0.0.1:{port}/v1/stream", key, 2, 2.0, args.fps, 0.5, proc.pid, msgs, camera)
            )
            time.sleep(1.0)
            rss_idle = tree_rss_bytes(proc.pid)
            print(
                f"server: {args.workers} worker(s), pid {proc.pid}, RSS {rss_idle / 2**20:.0f} MiB with no stream open "
                f"(all processes, after a warm-up); {os.cpu_count()} CPU cores",
                flush=True,
            )
            print(
                f"{'streams':>7} {'frames/s':>9} {'expected':>8} {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} "
                f"{'errors':>6} {'lost':>5} {'MiB/stream':>10} {'srv CPU':>7} {'load gen CPU':>12}",
                flush=True,
            )
            for n in counts:
                s = asyncio.run(
                    run_load(
                        f"ws://127.0.0.1:{port}/v1/stream",
                        key,
                        n,
                        args.duration,
                        args.fps,
                        args.warmup,
                        proc.pid,
                        msgs,
                        camera,
                        args.connect_interval,
                        db_url,
                    )
                )
                lat = np.array(s["latency"]) * 1000 if s["latency"] else np.array([np.nan])
                row = {
                    "streams": n,
                    "frames_per_s": s["answered"] / s["duration"],
                    "expected": n * args.fps,
                    "p50_ms": float(np.percentile(lat, 50)),
                    "p99_ms": float(np.percentile(lat, 99)),
                    "max_ms": float(lat.max()),
                    "errors": len(s["errors"]),
                    "lost": s["lost"],
                    "rss_idle_mib": rss_idle / 2**20,
                    "rss_open_mib": s["rss_open"] / 2**20,
                    "mib_per_stream": (s["rss_open"] - rss_idle) / 2**20 / max(1, n),
                    "server_cpu_cores": s["server_cpu"],
                    "loadgen_cpu_cores": s["client_cpu"],
                    "streams_per_worker": s["per_worker"],
                    "error_samples": s["errors"][:5],
                }
                results.append(row)
                print(
                    f"{n:>7} {row['frames_per_s']:>9.1f} {row['expected']:>8.0f} {row['p50_ms']:>7.1f} "
                    f"{row['p99_ms']:>7.1f} {row['max_ms']:>7.1f} {row['errors']:>6} {row['lost']:>5} "
                    f"{row['mib_per_stream']:>10.2f} {row['server_cpu_cores']:>7.2f} "
                    f"{row['loadgen_cpu_cores']:>12.2f}  per worker {row['streams_per_worker']}",
                    flush=True,
                )
                for e in s["errors"][:3]:
                    print(f"        error: {e}", flush=True)
                time.sleep(2.0)
        finally:
            stop_server(proc)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    ok = [r for r in results if r["errors"] == 0 and r["p99_ms"] < 50 and r["frames_per_s"] >= 0.98 * r["expected"]]
    if ok:
        print(
            f"largest load meeting p99 < 50 ms with no errors: {max(r['streams'] for r in ok)} streams "
            f"at {args.fps:g} frames/s"
        )
    else:
        print("no run met p99 < 50 ms with no errors")


if __name__ == "__main__":
    main()
