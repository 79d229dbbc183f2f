"""The device page's speed in headless Chromium: BlazePose frame rate and end-to-end latency.

Starts ``python -m physiopose.service serve`` (what ``physiopose serve`` runs; one worker, a fresh SQLite file)
on a free port, opens the page in Debian's Chromium (Playwright, ``--disable-gpu``: WebGL in software, so the page
runs BlazePose's inference on the CPU in WebAssembly) with a fake camera playing the bundled demo clip (30 fps,
looped), streams for ``--seconds`` per model and prints, per model, from the page's own counters
(``window.physiopose``):

* BlazePose frames/s: frames the page's loop took through BlazePose per second (last 30 frames);
* BlazePose ms: median time of one ``pose.send`` (the frame taken → landmarks);
* round trip ms: median time from sending a frame's landmarks to receiving its refined result;
* end to end ms: median (and 90th percentile) time from taking the frame to having drawn its refined 3D skeleton
  (BlazePose + sending + refinement + the WebSocket back + three.js render);
* refined / sent frames.

Run: ``python benchmarks/bench_device_page.py [--seconds 15] [--models lite,full,heavy]``. Needs the page's
assets (``npm ci --prefix device-page-npm``), ``/usr/bin/chromium`` and playwright. Prints the machine's load
average: other jobs on the 2 cores change the figures; compare models within one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "service"))
sys.path.insert(0, str(ROOT / "tests" / "service" / "device_page"))

MODELS = {"lite": "0", "full": "1", "heavy": "2"}


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def run_model(ctx: object, url: str, key: str, model: str, seconds: float) -> dict:
    page = ctx.new_page()  # type: ignore[attr-defined]
    page.goto(url + "/")
    page.fill("#key", key)
    page.click("#connect")
    page.wait_for_function("window.physiopose.state === 'ready'", timeout=20000)
    page.select_option("#model", MODELS[model])
    page.click("#start")
    page.wait_for_function("window.physiopose.refined >= 5", timeout=90000)  # models loaded, first results in
    page.evaluate("window.physiopose.e2eSamples.length = 0; window.physiopose.rttSamples.length = 0")
    page.evaluate("window.physiopose.blazeposeSamples.length = 0")
    c0 = page.evaluate("window.physiopose.captured")
    t0 = time.monotonic()
    time.sleep(seconds)
    s = page.evaluate(
        "(({captured, sent, refined, results, e2eSamples, rttSamples, blazeposeSamples}) =>"
        " ({captured, sent, refined, results, e2eSamples, rttSamples, blazeposeSamples}))(window.physiopose)"
    )
    elapsed = time.monotonic() - t0
    page.click("#stop")
    page.wait_for_function("window.physiopose.finished", timeout=30000)
    page.close()
    return {
        "model": model,
        "fps": (s["captured"] - c0) / elapsed,
        "blazepose_ms": percentile(s["blazeposeSamples"], 0.5),
        "rtt_ms": percentile(s["rttSamples"], 0.5),
        "e2e_ms": percentile(s["e2eSamples"], 0.5),
        "e2e_p90_ms": percentile(s["e2eSamples"], 0.9),
        "sent": s["sent"],
        "refined": s["refined"],
        "results": s["results"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="streaming time per model")
    ap.add_argument("--models", default="lite,full,heavy")
    args = ap.parse_args()
    from conftest import CHROMIUM, CHROMIUM_ARGS, demo_frames, write_y4m
    from playwright.sync_api import sync_playwright
    from service_helpers import ServerProcess, make_key

    from physiopose.service.page_assets import INSTALL_COMMAND
    from physiopose.service.routers.device_page import missing_assets

    missing = missing_assets()
    if missing:
        sys.exit(f"the page's assets are missing ({missing[0]}, ...): {INSTALL_COMMAND}")
    with tempfile.TemporaryDirectory(prefix="bench-device-page-") as tmp:
        t = Path(tmp)
        y4m = write_y4m(demo_frames(), t / "demo.y4m")
        db_url = f"sqlite:///{t / 'service.sqlite3'}"
        key = make_key(db_url, "bench")
        srv = ServerProcess(db_url, env={"PHYSIOPOSE_RECORD_DIR": str(t / "records")}).start()
        rows = []
        load0 = os.getloadavg()
        try:
            with sync_playwright() as p:
                camera = ["--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"]
                ctx = p.chromium.launch_persistent_context(
                    str(t / "profile"),
                    executable_path=CHROMIUM,
                    args=CHROMIUM_ARGS + camera + [f"--use-file-for-fake-video-capture={y4m}"],
                    headless=True,
                )
                for model in args.models.split(","):
                    rows.append(run_model(ctx, srv.url, key, model.strip(), args.seconds))
                ctx.close()
        finally:
            srv.stop()
        load1 = os.getloadavg()
    print(f"load average (1 min) before / after: {load0[0]:.2f} / {load1[0]:.2f} on {os.cpu_count()} cores")
    print(
        f"{'model':6} {'BlazePose fps':>13} {'BlazePose ms':>12} {'round trip ms':>13} {'e2e ms':>7} "
        f"{'e2e p90':>7} {'refined/sent':>12}"
    )
    for r in rows:
        print(
            f"{r['model']:6} {r['fps']:13.1f} {r['blazepose_ms']:12.0f} {r['rtt_ms']:13.1f} {r['e2e_ms']:7.0f} "
            f"{r['e2e_p90_ms']:7.0f} {r['refined']:>5}/{r['sent']:<6}"
        )


if __name__ == "__main__":
    main()
