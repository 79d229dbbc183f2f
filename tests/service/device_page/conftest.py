"""Fixtures for the device page's browser tests: a real ``physiopose serve``, headless Chromium, a fake camera.

Chromium is Debian's ``chromium`` (``/usr/bin/chromium``; Playwright cannot download its own browsers here),
driven by Playwright. The fake camera plays a ``.y4m`` clip written from the bundled demo video
(``physiopose/data/demo.mp4``) with OpenCV. Outside CI the tests skip when Chromium, Playwright or the page's
npm assets (``npm ci --prefix device-page-npm``) are missing; in CI (``CI=true``) they fail instead, so a missing
install step cannot pass unnoticed.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

import physiopose

CHROMIUM = os.environ.get("PHYSIOPOSE_CHROMIUM", "/usr/bin/chromium")
DEMO = Path(physiopose.__file__).resolve().parent / "data" / "demo.mp4"  # package data (also of an installed wheel)
WEBM_FRAMES = slice(36, 96)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _unavailable(reason: str) -> None:
    if os.environ.get("CI", "").lower() in ("1", "true"):
        pytest.fail(f"{reason} (CI installs it: see .ci/run)")
    pytest.skip(reason)


def _requirements() -> None:
    if not Path(CHROMIUM).exists():
        _unavailable(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _unavailable("playwright is not installed (pip install -e '.[dev]')")
    pytest.importorskip("fastapi")
    pytest.importorskip("cv2")
    from physiopose.service.page_assets import INSTALL_COMMAND
    from physiopose.service.routers.device_page import missing_assets

    missing = missing_assets()
    if missing:
        _unavailable(f"the device page's npm assets are not installed ({missing[0]}, ...): {INSTALL_COMMAND}")


def write_y4m(frames: list[Any], path: Path, fps: int = 30) -> Path:
    """Write BGR frames (all of one size, even width and height) as a YUV4MPEG2 4:2:0 clip."""
    import cv2

    h, w = frames[0].shape[:2]
    with open(path, "wb") as fh:
        fh.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for f in frames:
            fh.write(b"FRAME\n")
            fh.write(cv2.cvtColor(f, cv2.COLOR_BGR2YUV_I420).tobytes())
    return path


def demo_frames() -> list[Any]:
    import cv2

    cap = cv2.VideoCapture(str(DEMO))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


@pytest.fixture(scope="module")
def web_requirements() -> None:
    _requirements()


@pytest.fixture(scope="module")
def demo_y4m(tmp_path_factory: pytest.TempPathFactory, web_requirements: None) -> Path:
    """The bundled demo clip (640x360, 120 frames, 30 fps) as the fake camera's y4m file."""
    return write_y4m(demo_frames(), tmp_path_factory.mktemp("camera") / "demo.y4m")


@pytest.fixture(scope="module")
def demo_webm(tmp_path_factory: pytest.TempPathFactory, web_requirements: None) -> Path:
    """Frames 36-95 of the demo clip (2 s, the man on the box in view throughout) as VP8 WebM: browsers cannot
    decode the bundled file's MPEG-4 part 2 (mp4v). The page and physiopose.capture both read this file, so they
    see the same decoded frames."""
    import cv2

    path = tmp_path_factory.mktemp("clip") / "demo.webm"
    frames = demo_frames()[WEBM_FRAMES]
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), 30, (w, h))
    assert writer.isOpened(), "OpenCV cannot write VP8 WebM"
    for f in frames:
        writer.write(f)
    writer.release()
    return path


@pytest.fixture(scope="module")
def empty_y4m(tmp_path_factory: pytest.TempPathFactory, web_requirements: None) -> Path:
    """A camera that sees no person: 30 grey frames."""
    import numpy as np

    frames = [np.full((240, 320, 3), 128, np.uint8) for _ in range(30)]
    return write_y4m(frames, tmp_path_factory.mktemp("camera") / "empty.y4m")


@pytest.fixture(scope="module")
def device_server(tmp_path_factory: pytest.TempPathFactory, web_requirements: None) -> Iterator[Any]:
    """``python -m physiopose.service serve`` (as ``physiopose serve`` runs it) on a free port, a fresh SQLite
    file, a private session-record folder, and two tenants' keys."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/service
    from service_helpers import ServerProcess, make_key

    tmp = tmp_path_factory.mktemp("device-server")
    db_url = f"sqlite:///{tmp / 'service.sqlite3'}"
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b")}
    records = tmp / "records"
    srv = ServerProcess(
        db_url,
        env={"PHYSIOPOSE_RECORD_DIR": str(records), "PHYSIOPOSE_WARMUP": "0"},
        log_path=tmp / "server.log",
    ).start()
    srv.keys = keys
    srv.records = records
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def playwright_instance(web_requirements: None) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        yield p


@pytest.fixture
def launch(playwright_instance: Any, tmp_path: Path) -> Iterator[Any]:
    """``launch(camera=Path|None, fake_ui=True)``: a fresh Chromium profile; closed after the test."""
    contexts: list[Any] = []

    def _launch(camera: Path | None = None, fake_ui: bool = True) -> Any:
        args = list(CHROMIUM_ARGS)
        if camera is not None:
            args += ["--use-fake-device-for-media-stream", f"--use-file-for-fake-video-capture={camera}"]
        if fake_ui:
            args.append("--use-fake-ui-for-media-stream")
        profile = tmp_path / f"profile-{len(contexts)}"
        ctx = playwright_instance.chromium.launch_persistent_context(
            str(profile),
            executable_path=CHROMIUM,
            args=args,
            headless=True,
            viewport={"width": 1400, "height": 1000},
            accept_downloads=True,
        )
        contexts.append(ctx)
        return ctx

    yield _launch
    for ctx in contexts:
        ctx.close()


@pytest.fixture
def artefact_dir(tmp_path: Path) -> Path:
    """Where a test keeps its screenshots: ``$PHYSIOPOSE_TEST_ARTEFACTS`` if set, else the test's tmp folder."""
    env = os.environ.get("PHYSIOPOSE_TEST_ARTEFACTS")
    d = Path(env) if env else tmp_path / "artefacts"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def switch_webm(tmp_path_factory: pytest.TempPathFactory, web_requirements: None) -> Path:
    """Issue 24: 0.5 s of the demo at 60 frames/s, then the same frames shifted (wrapped) by half the image's width,
    as VP8 WebM. The man on the box is then cut by the image's edge and the woman walks where he stood: BlazePose
    loses him and finds her some frames later, 3.7-3.8 torso lengths from his hip mid-point (the page: 11 frames
    without a person, 0.18 s; ``physiopose.capture``: 5), a change of person by physiopose.people's rule."""
    import cv2
    import numpy as np

    frames = list(demo_frames()[WEBM_FRAMES])[:30]
    frames += [np.roll(f, f.shape[1] // 2, axis=1) for f in frames]
    path = tmp_path_factory.mktemp("clip") / "switch60.webm"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP80"), 60, (w, h))
    assert writer.isOpened(), "OpenCV cannot write VP8 WebM"
    for f in frames:
        writer.write(f)
    writer.release()
    return path
