"""The device page: ``GET /`` of ``physiopose serve`` (BlazePose in the browser, landmarks to ``/v1/stream``).

:data:`router` serves

* ``/`` — the page (``static/index.html``), or a 503 page naming the command that installs its assets;
* ``/web/<file>`` — the page's own script and style sheet (``static/``, package data);
* ``/vendor/pose/<file>`` and ``/vendor/three/<path>`` — the files of the npm packages ``@mediapipe/pose`` (its
  lite, full and heavy models and WebAssembly runtime) and ``three`` that the page loads: package data of the
  wheel (``physiopose/web/vendor``, copied and hash-checked by the build), or a checkout's ``web/node_modules``
  (``npm ci --prefix web``), or ``$PHYSIOPOSE_WEB_MODULES`` (:mod:`physiopose.web.assets`); nothing is fetched
  from elsewhere;
* ``/v1/sessions/{session_id}`` (summary) and ``/v1/sessions/{session_id}/landmarks.csv``, ``refined.trc``,
  ``angles.mot`` — a finished stream's refined frames (:mod:`physiopose.web.records`), written with
  :mod:`physiopose.io`'s writers, for the tenant that streamed them.
"""

from __future__ import annotations

import base64
import hashlib
import re
import tempfile
from pathlib import Path

import anyio
from fastapi import APIRouter, Depends, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, Response

from physiopose.service.context import json_response, require_principal
from physiopose.service.db import Principal
from physiopose.web import assets, records
from physiopose.web.assets import ENV_MODULES, POSE_FILES, THREE_FILES

__all__ = ["POSE_FILES", "node_modules", "router"]

STATIC = Path(__file__).parent / "static"
_PAGE_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
_TYPES = {
    ".js": "text/javascript",
    ".wasm": "application/wasm",
    ".data": "application/octet-stream",
    ".tflite": "application/octet-stream",
    ".binarypb": "application/octet-stream",
}


def _inline_script_hashes(html: str) -> str:
    """CSP hashes of the page's inline scripts (its import map): only those may run inline."""
    found = re.findall(r"<script[^>]*>(.+?)</script>", html, flags=re.S)
    return " ".join("'sha256-" + base64.b64encode(hashlib.sha256(s.encode()).digest()).decode() + "'" for s in found)


# the page loads nothing from another origin, and WebAssembly may compile (emscripten's loader needs eval)
CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-eval' 'wasm-unsafe-eval' "
    + _inline_script_hashes((STATIC / "index.html").read_text(encoding="utf-8"))
    + "; connect-src 'self'; "
    "img-src 'self' data: blob:; media-src 'self' blob: mediastream:; worker-src 'self' blob:; "
    "style-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)
_ASSET_CACHE = "public, max-age=86400"

router = APIRouter()


def node_modules() -> Path:
    """Where the page's npm files are: ``$PHYSIOPOSE_WEB_MODULES``, else the package's ``web/vendor`` (a wheel),
    else ``<repository>/web/node_modules`` (a checkout): :func:`physiopose.web.assets.asset_root`."""
    return assets.asset_root()


def missing_assets() -> list[str]:
    """The asset files the page needs that are not installed (empty when it can run)."""
    return assets.missing(node_modules())


def _missing_page(missing: list[str]) -> str:
    shown = "".join(f"<li><code>{m}</code></li>" for m in missing[:6])
    more = f"<li>… and {len(missing) - 6} more</li>" if len(missing) > 6 else ""
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8><title>physiopose: page assets missing</title>"
        "</head><body><h1>The device page's assets are not installed</h1>"
        f"<p>The page runs BlazePose in your browser from files this server serves itself, and it cannot find "
        f"them under <code>{node_modules()}</code>:</p><ul>{shown}{more}</ul>"
        "<p>A wheel of physiopose carries them (its build copies them in); a checkout installed in editable mode "
        "serves them from <code>web/node_modules</code>: install them there with <code>npm ci --prefix web</code> "
        f"(Node.js and npm needed), or point <code>{ENV_MODULES}</code> at a <code>node_modules</code> "
        "folder holding <code>@mediapipe/pose</code> and <code>three</code>, then reload.</p>"
        "<p>The REST and WebSocket API (<code>/v1/...</code>) work without them.</p></body></html>"
    )


@router.get("/", include_in_schema=False)
async def index() -> Response:
    missing = missing_assets()
    if missing:
        return HTMLResponse(_missing_page(missing), status_code=503, headers={"cache-control": "no-store"})
    return FileResponse(
        STATIC / "index.html",
        media_type="text/html",
        headers={"content-security-policy": CSP, "cache-control": "no-cache"},
    )


@router.get("/web/{name}", include_in_schema=False)
async def page_file(name: str) -> Response:
    if name not in _PAGE_FILES:
        raise HTTPException(404, "no such file")
    return FileResponse(STATIC / name, media_type=_PAGE_FILES[name], headers={"cache-control": "no-cache"})


def _asset(path: Path) -> Response:
    if not path.is_file():
        raise HTTPException(404, "asset not installed: run `npm ci --prefix web`")
    return FileResponse(
        path, media_type=_TYPES.get(path.suffix, "application/octet-stream"), headers={"cache-control": _ASSET_CACHE}
    )


@router.get("/vendor/pose/{name}", include_in_schema=False)
async def pose_file(name: str) -> Response:
    if name not in POSE_FILES:
        raise HTTPException(404, "no such file")
    return _asset(node_modules() / "@mediapipe" / "pose" / name)


@router.get("/vendor/three/{path:path}", include_in_schema=False)
async def three_file(path: str) -> Response:
    if path not in THREE_FILES:
        raise HTTPException(404, "no such file")
    return _asset(node_modules() / "three" / path)


# --- a finished session's refined frames ---------------------------------------------------------------------
_DOWNLOADS = {
    "landmarks.csv": "text/csv",
    "landmarks.csv.meta.json": "application/json",
    "refined.trc": "text/plain",
    "angles.mot": "text/plain",
}


def _load(session_id: str, principal: Principal) -> records.FinishedRecord:
    try:
        return records.load(session_id, principal.tenant_id)
    except records.RecordError:
        raise HTTPException(
            404,
            f"no finished session {session_id!r} of your tenant: records exist only for streams opened with "
            f"?record=1, after they end, for {records.TTL_S} s",
        ) from None


def render_download(rec: records.FinishedRecord, name: str) -> bytes:
    """The file ``name`` of a finished record, written by :mod:`physiopose.io` (as ``physiopose run`` does)."""
    from physiopose import io as pio
    from physiopose.engine.angles import ANGLE_NAMES
    from physiopose.engine.skeleton import LANDMARK_NAMES

    a, m = rec.arrays, rec.meta
    if rec.frames == 0:
        raise ValueError("the session has no refined frame")
    with tempfile.TemporaryDirectory(prefix="physiopose-download-") as tmp:
        out = Path(tmp)
        if name.startswith("landmarks.csv"):
            seq = pio.LandmarkSequence(
                time_s=a["time_s"],
                normalized=a["normalized"],
                world=a["world"],
                visibility=a["visibility"],
                fps=m["fps"],
                refined=a["refined"],
                refined_camera=a["refined_camera"],
                width=m["width"],
                height=m["height"],
                source="device page stream",
            )
            pio.write_landmarks(out / "landmarks.csv", seq, width=m["width"], height=m["height"], fps=m["fps"])
        elif name == "refined.trc":
            pio.write_trc(out / name, a["time_s"], a["refined"], LANDMARK_NAMES, units="m", data_rate=m["fps"])
        else:
            cols = {k: a["angles"][:, i] for i, k in enumerate(ANGLE_NAMES)}
            pio.write_mot(out / name, a["time_s"], cols, in_degrees=True)
        return (out / name).read_bytes()


@router.get("/v1/sessions/{session_id}", tags=["sessions"], summary="A finished recorded stream's summary")
async def session_summary(session_id: str, principal: Principal = Depends(require_principal)) -> Response:
    rec = await anyio.to_thread.run_sync(_load, session_id, principal)
    summary = rec.summary()
    summary["downloads"] = [f"/v1/sessions/{session_id}/{n}" for n in _DOWNLOADS]
    return json_response(summary)


@router.get(
    "/v1/sessions/{session_id}/{name}",
    tags=["sessions"],
    summary="A finished recorded stream's refined frames: landmarks.csv (+ .meta.json), refined.trc, angles.mot",
    response_class=Response,
)
async def session_download(session_id: str, name: str, principal: Principal = Depends(require_principal)) -> Response:
    if name not in _DOWNLOADS:
        raise HTTPException(404, f"no download {name!r}: one of {', '.join(_DOWNLOADS)}")
    rec = await anyio.to_thread.run_sync(_load, session_id, principal)
    try:
        body = await anyio.to_thread.run_sync(render_download, rec, name)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    return Response(
        body,
        media_type=_DOWNLOADS[name],
        headers={"content-disposition": f'attachment; filename="{session_id[:8]}-{name}"'},
    )
