"""Replays the attacks of issue 10 against a local physiopose server while legitimate streams run.

Starts ``python -m physiopose.service serve --workers 2`` (as ``physiopose serve``) on a free port of 127.0.0.1
with a fresh SQLite file and info-level logging, opens N legitimate 30 frames/s streams (default 10) that run for
the whole benchmark, then replays one attack after the other. Per attack it prints the status the attacker saw,
the server's peak resident memory (supervisor + workers, sampled every 20 ms) during the attack, and the p99
round-trip latency (send -> result) of the legitimate streams' frames sent during the attack.

Target (issues 10 and 22): under every attack the legitimate streams keep p99 < 50 ms and lose nothing, and the
server stays under 1.5 GiB (summed PSS: pages shared between the supervisor and its workers counted once). Issue 22
added the attacks of a hostile tenant: endless request headers, a CSV of 100,000 columns, a tenant flooding 30
streams as fast as it can, and maximum-size jobs (36,000 frames, one and three at once).

    python benchmarks/abuse_service.py                 # 10 legitimate streams, 2 workers
    python benchmarks/abuse_service.py --streams 20    # issue 22's loads: 20 and 60 legitimate streams
    python benchmarks/abuse_service.py --streams 60 --only header,wide,flood,maxjob
    python benchmarks/abuse_service.py --streams 5 --workers 1

Every request goes to 127.0.0.1 only; each attack is bounded in count and time, and the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load_service import (  # noqa: E402
    encode_frames,
    free_port,
    start_server,
    stop_server,
    tree_cpu_seconds,
    tree_pids,
    tree_rss_bytes,
)

MiB = 1024 * 1024


def busy_cpu_seconds() -> float:
    """CPU time the whole machine has spent busy (all processes), from /proc/stat."""
    import os

    with open("/proc/stat") as fh:
        f = [int(v) for v in fh.readline().split()[1:]]
    return (f[0] + f[1] + f[2] + f[5] + f[6] + f[7]) / os.sysconf("SC_CLK_TCK")


def pss_bytes(pid: int) -> int:
    """Proportional set size of a process (Linux /proc/<pid>/smaps_rollup): its private pages plus its share of
    the pages it shares (the workers share the supervisor's imports copy-on-write)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as fh:
            for line in fh:
                if line.startswith("Pss:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def tree_pss_bytes(pid: int) -> int:
    return sum(pss_bytes(p) for p in tree_pids(pid))


class Sampler(threading.Thread):
    """Samples the server's resident memory and PSS (all its processes) every 50 ms."""

    def __init__(self, pid: int):
        super().__init__(daemon=True)
        self.pid = pid
        self.samples: list[tuple[float, int, int]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.samples.append((time.perf_counter(), tree_rss_bytes(self.pid), tree_pss_bytes(self.pid)))
            time.sleep(0.05)

    def peak(self, t0: float, t1: float) -> int:
        return max((r for t, r, _ in self.samples if t0 <= t <= t1), default=0)

    def peak_pss(self, t0: float, t1: float) -> int:
        return max((p for t, _, p in self.samples if t0 <= t <= t1), default=0)


class Legit:
    """N streams sending frames on a fixed 30 Hz schedule; records (send time, round trip) of every result."""

    def __init__(self, url: str, keys: list[str], n: int, msgs: list[str], camera: dict, fps: float = 30.0):
        self.url, self.keys, self.n, self.msgs, self.camera, self.fps = url, keys, n, msgs, camera, fps
        self.records: list[tuple[float, float]] = []
        self.sends: list[float] = []  # send time of every frame
        self.errors: collections.Counter = collections.Counter()
        self.stopping = False
        self.tasks: list[asyncio.Task] = []

    async def start(self) -> None:
        for i in range(self.n):
            self.tasks.append(asyncio.create_task(self._stream(i)))
            await asyncio.sleep(0.05)

    async def _stream(self, i: int) -> None:
        import websockets

        sent: dict[int, float] = {}
        async with websockets.connect(
            self.url,
            additional_headers={"Authorization": f"Bearer {self.keys[i % len(self.keys)]}"},  # 32 streams a key
            max_size=2**22,
            compression=None,
            open_timeout=60,
        ) as ws:
            await ws.send(
                json.dumps({"type": "start", "fps": self.fps, "camera": self.camera, "participant_id": f"legit-{i}"})
            )
            assert json.loads(await ws.recv())["type"] == "started"

            async def receiver() -> None:
                async for raw in ws:
                    now = time.perf_counter()
                    d = json.loads(raw)
                    if d["type"] == "result":
                        t0 = sent.pop(d["seq"], None)
                        if t0 is not None:
                            self.records.append((t0, now - t0))
                    elif d["type"] == "error":
                        self.errors[d["code"]] += 1
                    elif d["type"] == "ended":
                        return

            rtask = asyncio.create_task(receiver())
            prefix = len('{"type": "frame", "seq": 0')
            t_start = time.perf_counter() + 0.5
            k = 0
            while not self.stopping:
                delay = t_start + k / self.fps - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                msg = self.msgs[(k + 97 * i) % len(self.msgs)]  # independent people (load_service.py's offsets)
                sent[k] = time.perf_counter()
                self.sends.append(sent[k])
                await ws.send(f'{{"type": "frame", "seq": {k:d}' + msg[prefix:])
                k += 1
            await asyncio.sleep(0.5)
            self.errors["lost"] += len(sent)
            await ws.send('{"type": "end"}')
            await asyncio.wait_for(rtask, 30)

    def p99(self, t0: float, t1: float) -> tuple[float, int]:
        lat = [d for t, d in self.records if t0 <= t <= t1]
        return (float(np.percentile(lat, 99)) * 1000 if lat else float("nan")), len(lat)

    def lost(self, t0: float, t1: float) -> int:
        """Frames sent in the window that got no result (rejected, e.g. ``rate_limited``, or never answered)."""
        return sum(1 for t in self.sends if t0 <= t <= t1) - sum(1 for t, _ in self.records if t0 <= t <= t1)

    async def stop(self) -> None:
        self.stopping = True
        await asyncio.gather(*self.tasks, return_exceptions=True)


def _legit_process(url: str, keys: list[str], n: int, conn) -> None:
    """Child process: runs the legitimate streams until told to stop, then sends back their records.

    A process of its own, so that the attackers' client work (this benchmark's other process) does not delay the
    legitimate streams' own sending and receiving: the latency measured is the server's.
    """

    async def run() -> None:
        msgs, camera, _ = encode_frames(300, 30.0)
        legit = Legit(url, keys, n, msgs, camera)
        await legit.start()
        await asyncio.sleep(2.0)
        conn.send("ready")
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, conn.recv)
        await legit.stop()
        conn.send((legit.records, legit.sends, dict(legit.errors)))

    asyncio.run(run())


class LegitRemote:
    """The legitimate streams in a child process (see :func:`_legit_process`)."""

    def __init__(self, url: str, keys: list[str], n: int):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_legit_process, args=(url, keys, n, child), daemon=True)
        self.records: list[tuple[float, float]] = []
        self.sends: list[float] = []
        self.errors: dict = {}

    async def start(self) -> None:
        self.proc.start()
        loop = asyncio.get_running_loop()
        assert await loop.run_in_executor(None, self.conn.recv) == "ready"

    async def stop(self) -> None:
        if not self.proc.is_alive():
            return
        self.conn.send("stop")
        loop = asyncio.get_running_loop()
        self.records, self.sends, self.errors = await loop.run_in_executor(None, self.conn.recv)
        self.proc.join(30)

    p99 = Legit.p99
    lost = Legit.lost


def counts(statuses: list) -> str:
    c = collections.Counter(statuses)
    return ", ".join(f"{k} x{v}" if v > 1 else str(k) for k, v in sorted(c.items(), key=lambda kv: str(kv[0])))


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def tiled_recording(n: int):
    from physiopose import io as pio
    from physiopose.synthetic import synthetic_recording

    rec = synthetic_recording(n_frames=300, fps=30.0, seed=9)
    reps = -(-n // 300)
    return rec, pio.LandmarkSequence(
        time_s=np.arange(n) / 30.0,
        normalized=np.tile(rec.normalized, (reps, 1, 1))[:n],
        world=np.tile(rec.world, (reps, 1, 1))[:n],
        visibility=np.tile(rec.visibility, (reps, 1))[:n],
        fps=30.0,
    )


def zstd_parquet(path: Path) -> bytes:
    """The table of ``path`` rewritten with zstd at its highest level (issue 22's 2.6 MB file of 36,000 frames)."""
    import pyarrow.parquet as pq

    out = path.with_suffix(".zstd.parquet")
    pq.write_table(pq.read_table(path), out, compression="zstd", compression_level=22)
    return out.read_bytes()


async def main_async(args: argparse.Namespace) -> list[tuple]:  # noqa: C901
    import httpx
    import websockets

    from physiopose import io as pio
    from physiopose.engine.bones import BoneRatioState
    from physiopose.service.auth import create_api_key, parse_key
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    tmp = Path(tempfile.mkdtemp(prefix="physiopose-abuse-"))
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    upgrade(db_url)
    storage = Storage(db_url)
    legit_keys = [create_api_key(storage, "clinic") for _ in range(-(-args.streams // 30))]
    legit_key = legit_keys[0]
    flood_keys = [create_api_key(storage, "flooder") for _ in range(2)]
    attacker_key = create_api_key(storage, "attacker")
    doomed_key = create_api_key(storage, "attacker")
    storage.close()

    # payloads, built before anything is measured (the load generator shares this process)
    msgs, camera, _ = encode_frames(300, 30.0)
    rec, long_seq = tiled_recording(30_001)
    long_parquet = pio.write_landmarks(tmp / "long.parquet", long_seq).read_bytes()
    mid_parquet = pio.write_landmarks(tmp / "mid.parquet", tiled_recording(3_000)[1]).read_bytes()
    zeros_body = b"[" + b"0," * (25 * MiB) + b"0]"
    lists_body = b"[" + b"[]," * (50 * MiB // 3) + b"[]]"
    big_body = b" " * (100 * MiB)
    zero_frames = pio.write_landmarks_json(
        tmp / "z.json",
        pio.LandmarkSequence(
            time_s=np.arange(3) / 30.0,
            normalized=np.zeros((3, 33, 3)),
            world=np.zeros((3, 33, 3)),
            visibility=np.ones((3, 33)),
            fps=30.0,
        ),
    ).read_bytes()
    far = long_seq.world[:30].copy()
    far[5, 3, 0] = 1e300
    far_frames = pio.write_landmarks_json(
        tmp / "far.json",
        pio.LandmarkSequence(
            time_s=np.arange(30) / 30.0,
            normalized=long_seq.normalized[:30],
            world=far,
            visibility=long_seq.visibility[:30],
            fps=30.0,
        ),
    ).read_bytes()
    wide_csv = (",".join(f"c{i}" for i in range(100_000)) + "\n" + ",".join(["1"] * 100_000) + "\n").encode()
    wide_csv_3000 = (",".join(f"c{i}" for i in range(3_000)) + "\n" + ",".join(["1"] * 3_000) + "\n").encode()
    max_parquet = zstd_parquet(pio.write_landmarks(tmp / "max.parquet", tiled_recording(36_000)[1]))
    key_id = parse_key(attacker_key)[0]
    bogus = [f"ppk_{key_id}_" + f"{i:043d}" for i in range(2000)]

    port = free_port()
    log_path = tmp / "server.log"
    proc = start_server(db_url, args.workers, port, log_path, ["--log-level", "info"])
    url = f"http://127.0.0.1:{port}"
    ws_url = f"ws://127.0.0.1:{port}/v1/stream"
    sampler = Sampler(proc.pid)
    sampler.start()
    rows: list[tuple] = []
    legit = LegitRemote(ws_url, legit_keys, args.streams)
    try:
        await legit.start()
        await asyncio.sleep(1.0)  # streams running
        async with httpx.AsyncClient(base_url=url, timeout=300) as client:

            def cpu_marks() -> tuple[float, float, float]:
                import os

                return busy_cpu_seconds(), tree_cpu_seconds(proc.pid), tree_cpu_seconds(os.getpid())

            async def attack(name: str, coro, min_s: float = 4.0, tag: str = "issue10") -> None:
                if args.only and tag not in args.only:
                    coro.close()
                    return
                t0 = time.perf_counter()
                c0 = cpu_marks()
                try:
                    status = await coro
                except Exception as exc:  # noqa: BLE001 - one attack's client failing must not lose the table
                    status = f"benchmark client failed: {type(exc).__name__}"
                rest = min_s - (time.perf_counter() - t0)
                if rest > 0:
                    await asyncio.sleep(rest)
                t1 = time.perf_counter()
                c1 = cpu_marks()
                # cores busy with processes that are neither the server nor this benchmark (other jobs on the host)
                others = ((c1[0] - c0[0]) - (c1[1] - c0[1]) - (c1[2] - c0[2])) / (t1 - t0)
                peaks = sampler.peak(t0, t1) / MiB, sampler.peak_pss(t0, t1) / MiB
                clients = (c1[2] - c0[2]) / (t1 - t0)  # this benchmark's own clients (attacker and legitimate)
                rows.append((name, status, *peaks, max(0.0, others), clients, t0, t1))
                print(f"  {name}: {status}", file=sys.stderr, flush=True)

            async def post(
                body: bytes, ctype: str = "application/json", query: str = "?fps=30", key: str = attacker_key
            ) -> int:
                r = await client.post(
                    "/v1/refine" + query, content=body, headers={**bearer(key), "Content-Type": ctype}
                )
                await r.aread()
                return r.status_code

            async def nothing() -> str:
                return "-"

            await attack(f"none ({args.streams} legitimate streams at 30 frames/s)", nothing(), 6.0, tag="none")

            # --- issue 22: a hostile tenant (and a hostile stranger) ---------------------------------------------
            async def endless_headers(n_conns: int = 16, megabytes: int = 64) -> str:
                line = b"X-Filler: " + b"a" * 7988 + b"\r\n"

                async def one_conn() -> tuple[str, int]:
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)

                    async def answer() -> bytes:  # read while writing: the reset after the answer would drop it
                        try:
                            return await asyncio.wait_for(reader.read(64), 60)
                        except (OSError, TimeoutError):
                            return b""

                    got = asyncio.create_task(answer())
                    writer.write(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                    sent = 0
                    try:
                        for _ in range(megabytes * MiB // len(line)):
                            if got.done():
                                break
                            writer.write(line)
                            sent += len(line)
                            await writer.drain()
                    except OSError:  # refused and closed by the server
                        pass
                    reply = await got
                    writer.close()
                    return (reply[9:12].decode("ascii", "replace") if reply else "closed"), sent

                res = await asyncio.gather(*[one_conn() for _ in range(n_conns)])
                return f"{counts([r[0] for r in res])}; {sum(r[1] for r in res) / MiB:.0f} MiB written before"

            await attack("16 connections x 64 MiB of header lines", endless_headers(), tag="header")

            async def wide(body: bytes) -> str:
                t = time.perf_counter()
                r = await client.post(
                    "/v1/refine?fps=30", content=body, headers={**bearer(attacker_key), "Content-Type": "text/csv"}
                )
                took = time.perf_counter() - t
                return f"{r.status_code} in {took:.2f} s, a {len(r.content)} B reply to {len(body) / 1e3:.0f} kB"

            await attack("CSV header of 100,000 columns", wide(wide_csv), tag="wide")
            await attack("CSV header of 3,000 columns", wide(wide_csv_3000), 2.0, tag="wide")

            async def flood(n: int = 30, seconds: float = 8.0) -> str:
                import orjson

                stats: collections.Counter = collections.Counter()
                stop_at = time.perf_counter() + seconds

                async def one_stream(i: int) -> None:
                    try:
                        async with websockets.connect(
                            ws_url,
                            additional_headers=bearer(flood_keys[i % len(flood_keys)]),
                            max_size=2**22,
                            compression=None,
                        ) as ws:
                            await ws.send(json.dumps({"type": "start", "fps": 30, "camera": camera}))
                            first = json.loads(await ws.recv())
                            if first["type"] != "started":
                                stats[first.get("code", first["type"])] += 1
                                return

                            async def rx() -> None:
                                async for raw in ws:
                                    d = orjson.loads(raw)
                                    stats[d.get("code") or d["type"]] += 1

                            rt = asyncio.create_task(rx())
                            k = 0
                            while time.perf_counter() < stop_at:
                                await ws.send(msgs[(k + 53 * i) % len(msgs)])
                                k += 1
                                if k % 8 == 0:
                                    await asyncio.sleep(0)
                            stats["sent"] += k
                            rt.cancel()
                    except websockets.ConnectionClosed as exc:
                        stats[f"closed {exc.rcvd.code if exc.rcvd else 'none'}"] += 1
                    except OSError as exc:
                        stats[type(exc).__name__] += 1

                await asyncio.gather(*[one_stream(i) for i in range(n)])
                return ", ".join(f"{k} {v}" for k, v in stats.most_common())

            await attack("a tenant floods 30 streams as fast as it can (8 s)", flood(), tag="flood")

            async def max_jobs(n: int) -> str:
                async def one_job(i: int) -> str:
                    t = time.perf_counter()
                    size = 0
                    try:
                        async with client.stream(
                            "POST",
                            "/v1/refine",
                            content=max_parquet,
                            headers={**bearer(attacker_key), "Content-Type": "application/vnd.apache.parquet"},
                            timeout=1800,  # one took 164 s on the loaded 2-core host; three share two workers
                        ) as r:
                            async for piece in r.aiter_raw():  # counted, not kept: 159 MB each
                                size += len(piece)
                    except httpx.HTTPError as exc:
                        return f"{type(exc).__name__} after {time.perf_counter() - t:.0f} s"
                    return f"{r.status_code} ({size / 1e6:.0f} MB, {time.perf_counter() - t:.0f} s)"

                return "; ".join(await asyncio.gather(*[one_job(i) for i in range(n)]))

            await attack(
                f"one job of 36,000 frames ({len(max_parquet) / 1e6:.1f} MB Parquet)", max_jobs(1), tag="maxjob"
            )
            await attack("three jobs of 36,000 frames at once", max_jobs(3), tag="maxjob")

            # before the big jobs: afterwards freed memory is reused and the growth would read low
            async def idle_streams() -> str:
                before = tree_rss_bytes(proc.pid)
                socks = []
                for _ in range(100):
                    ws = await websockets.connect(ws_url, additional_headers=bearer(attacker_key))
                    await ws.send(json.dumps({"type": "start", "fps": 30, "camera": camera}))
                    await ws.recv()
                    for k in range(3):  # a few frames (compression contexts, solver state), then silence
                        await ws.send(msgs[k])
                        await ws.recv()
                    socks.append(ws)
                await asyncio.sleep(1.0)
                grown = tree_rss_bytes(proc.pid) - before
                for ws in socks:
                    await ws.close()
                return f"{grown / MiB / 100:.2f} MiB per idle stream"

            await attack("100 idle streams (3 frames each, then silent)", idle_streams())

            async def one(body: bytes) -> str:
                return str(await post(body))

            await attack("50 MB JSON [0,0,...,0]", one(zeros_body))
            await attack("50 MB JSON [[],[],...]", one(lists_body))

            async def chunked() -> str:
                async def gen():
                    for i in range(0, len(big_body), MiB):
                        yield big_body[i : i + MiB]

                r = await client.post(
                    "/v1/refine?fps=30",
                    content=gen(),
                    headers={**bearer(attacker_key), "Content-Type": "application/json"},
                )
                return str(r.status_code)

            await attack("100 MB body without Content-Length", chunked())

            async def batch() -> str:
                t = time.perf_counter()
                r = await client.post(
                    "/v1/refine",
                    content=long_parquet,
                    headers={**bearer(attacker_key), "Content-Type": "application/vnd.apache.parquet"},
                )
                body = await r.aread()
                return f"{r.status_code}, {len(body) / 1e6:.0f} MB in {time.perf_counter() - t:.0f} s"

            await attack("batch refine of 30,001 frames (Parquet)", batch())

            async def many() -> str:
                res = await asyncio.gather(
                    *[post(mid_parquet, "application/vnd.apache.parquet", "") for _ in range(12)]
                )
                return counts(res)

            await attack("12 concurrent refines of 3,000 frames", many())

            async def key_in_log() -> str:
                async with websockets.connect(ws_url + "?api_key=" + legit_key) as ws:
                    await ws.send(json.dumps({"type": "start", "fps": 30}))
                    await ws.recv()
                    await ws.send('{"type": "end"}')
                    await ws.recv()
                await asyncio.sleep(1.0)
                text = log_path.read_text()
                secret = parse_key(legit_key)[1]
                return f"key in the info log: {'YES' if secret in text else 'no'}"

            await attack("?api_key= on the WebSocket", key_in_log())

            async def degenerate() -> str:
                out = []
                async with websockets.connect(ws_url, additional_headers=bearer(attacker_key)) as ws:
                    await ws.send(json.dumps({"type": "start", "fps": 30, "camera": camera}))
                    await ws.recv()
                    n0, w0 = rec.normalized[0].copy(), rec.world[0].copy()
                    n0[15], w0[15] = n0[13], w0[13]
                    for n, w in (
                        (np.zeros((33, 2)), np.zeros((33, 3))),
                        (np.full((33, 2), 0.5), np.full((33, 3), 0.1)),
                        (np.full((33, 2), 1e-300), np.full((33, 3), 1e-300)),
                        (n0[:, :2], w0),
                    ):
                        await ws.send(
                            json.dumps(
                                {
                                    "type": "frame",
                                    "normalized": n.tolist(),
                                    "world": w.tolist(),
                                    "visibility": [1.0] * 33,
                                }
                            )
                        )
                        out.append(json.loads(await ws.recv()).get("code", "result"))
                out.append(f"REST {await post(zero_frames, query='?fps=30&width=640&height=480')}")
                return counts(out)

            await attack("degenerate first frames (WS x4, REST)", degenerate())

            async def bad_states() -> str:
                good = BoneRatioState.initial().to_dict()
                huge = json.loads(json.dumps(good))
                huge["n_updates"]["ulna"] = 2**70
                near = json.loads(json.dumps(good))
                near["n_updates"]["ulna"] = 2**63 - 5
                bodies = [
                    json.dumps({"bone_ratios": good}).replace("0.0862", "NaN", 1),
                    json.dumps({"bone_ratios": good}).replace("0.0862", "Infinity", 1),
                    json.dumps({"bone_ratios": huge}),
                    json.dumps({"bone_ratios": near}),
                ]
                out = []
                for b in bodies:
                    r = await client.put(
                        "/v1/participants/x",
                        content=b,
                        headers={**bearer(attacker_key), "Content-Type": "application/json"},
                    )
                    out.append(r.status_code)
                async with websockets.connect(ws_url, additional_headers=bearer(attacker_key)) as ws:
                    await ws.send(json.dumps({"type": "start", "fps": 30, "bone_ratios": huge}))
                    out.append("WS " + json.loads(await ws.recv()).get("code", "started"))
                out.append(f"1e300 upload {await post(far_frames)}")
                return counts(out)

            await attack("NaN/Inf ratios, n_updates 2**70 / 2**63, 1e300", bad_states())

            async def slowloris() -> str:
                conns = []
                for _ in range(100):
                    reader, writer = await asyncio.open_connection("127.0.0.1", port)
                    writer.write(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                    await writer.drain()
                    conns.append((reader, writer))
                t = time.perf_counter()
                closed = await asyncio.gather(
                    *[asyncio.wait_for(r.read(), 60) for r, _ in conns], return_exceptions=True
                )
                took = time.perf_counter() - t
                for _, w in conns:
                    w.close()
                n = sum(1 for c in closed if c == b"")
                return f"{n}/100 closed by the server after {took:.0f} s"

            await attack("slowloris: 100 sockets, headers never end", slowloris())

            async def revoked() -> str:
                async with websockets.connect(ws_url, additional_headers=bearer(doomed_key)) as ws:
                    await ws.send(json.dumps({"type": "start", "fps": 30}))
                    await ws.recv()
                    st = Storage(db_url)
                    st.revoke_key(parse_key(doomed_key)[0])
                    st.close()
                    t = time.perf_counter()
                    try:
                        while True:
                            await ws.recv()
                    except websockets.ConnectionClosed as exc:
                        return (
                            f"stream closed {exc.rcvd.code} {exc.rcvd.reason.split(':')[0]} after "
                            f"{time.perf_counter() - t:.0f} s"
                        )

            await attack("revoke the key of an open stream", revoked())

            async def headers() -> str:
                r = await client.get("/v1/participants", headers=bearer(legit_key))
                return f"nosniff: {r.headers.get('x-content-type-options')}, cache: {r.headers.get('cache-control')}"

            await attack("security headers on /v1/participants", headers(), 1.0)

            # last: they get this address throttled for a minute
            async def bogus_keys(rate: float, seconds: float) -> str:
                statuses = []

                async def one_req(k: str) -> None:
                    try:
                        r = await client.get("/v1/participants", headers=bearer(k))
                        statuses.append(r.status_code)
                    except httpx.HTTPError as exc:  # the load generator's own connection races under load
                        statuses.append(f"client {type(exc).__name__}")

                pending = []
                t0 = time.perf_counter()
                for i in range(int(rate * seconds)):
                    delay = t0 + i / rate - time.perf_counter()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    pending.append(asyncio.create_task(one_req(bogus[i % len(bogus)])))
                await asyncio.gather(*pending)
                return counts(statuses)

            await attack("well-formed bogus keys, 25/s for 8 s", bogus_keys(25, 8))
            await attack("well-formed bogus keys, 300/s for 4 s", bogus_keys(300, 4))
    finally:
        await legit.stop()
        sampler.stop.set()
        stop_server(proc)
    # the p99 of each window, now that the child has sent its records
    rows = [
        (name, status, peak, pss, others, clients, *legit.p99(t0, t1), legit.lost(t0, t1))
        for name, status, peak, pss, others, clients, t0, t1 in rows
    ]
    t_all = (legit.records[0][0], legit.records[-1][0]) if legit.records else (0, 0)
    p99, n = legit.p99(*t_all)
    rows.append(
        (
            "whole run",
            f"legitimate stream errors: {legit.errors or 'none'}",
            sampler.peak(0, float("inf")) / MiB,
            sampler.peak_pss(0, float("inf")) / MiB,
            float("nan"),
            float("nan"),
            p99,
            n,
            len(legit.sends) - len(legit.records),
        )
    )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=10, help="legitimate 30 frames/s streams")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--only",
        type=lambda v: set(v.split(",")),
        default=None,
        help="comma-separated attack groups: none, header, wide, flood, maxjob (issue 22), issue10 (all the others)",
    )
    args = ap.parse_args()
    rows = asyncio.run(main_async(args))
    w = max(len(r[0]) for r in rows)
    s = max(len(r[1]) for r in rows)
    print(
        f"{'attack':<{w}}  {'status seen':<{s}}  {'peak RSS':>8}  {'peak PSS':>8}  {'legit p99 ms':>12}  "
        f"{'frames':>6}  {'lost':>5}  {'other load':>10}  {'clients':>7}"
    )
    for name, status, peak, pss, others, clients, p99, n, lost in rows:
        print(
            f"{name:<{w}}  {status:<{s}}  {peak:8.0f}  {pss:8.0f}  {p99:12.1f}  {n:6d}  {lost:5d}  {others:10.2f}"
            f"  {clients:7.2f}"
        )
    print(
        "peak RSS / PSS: MiB of the server's processes (summed RSS counts the pages the workers share with the "
        "supervisor once per process, PSS once); legit p99: round trip of the legitimate streams' frames sent during "
        "the attack; lost: frames they sent meanwhile that got no result; other load: cores used meanwhile by "
        "processes outside the server and this benchmark (the host is shared); clients: cores this benchmark's own "
        "clients used (the attacker's and the legitimate streams', on the same host as the server)"
    )


if __name__ == "__main__":
    main()
