"""The device page: ``GET /`` of ``physiopose serve`` (BlazePose in the browser, landmarks to ``/v1/stream``).

:data:`router` serves

* ``/`` — the page (``physiopose/service/static/index.html``), or a 503 page naming the command that installs its
  assets;
* ``/web/<file>`` — the page's own script and style sheet (``static/``, package data);
* ``/vendor/pose/<file>`` and ``/vendor/three/<path>`` — the files of the npm packages ``@mediapipe/pose`` (its
  lite, full and heavy models and WebAssembly runtime) and ``three`` that the page loads: package data of the
  wheel (``physiopose/service/vendor``, copied and hash-checked by the build), or a checkout's
  ``device-page-npm/node_modules`` (``npm ci --prefix device-page-npm``), or ``$PHYSIOPOSE_WEB_MODULES``
  (:mod:`physiopose.service.page_assets`); nothing is fetched from elsewhere.

The page records its streams (``?record=1``); their downloads are :mod:`physiopose.service.routers.sessions`.
"""

from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse, HTMLResponse, Response

from physiopose.service import page_assets
from physiopose.service.page_assets import ENV_MODULES, INSTALL_COMMAND, NPM_FOLDER, POSE_FILES, THREE_FILES

__all__ = ["CSP", "STATIC", "missing_assets", "node_modules", "router"]

STATIC = Path(__file__).resolve().parents[1] / "static"
"""The page's own files (package data)."""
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
    """Where the page's npm files are: ``$PHYSIOPOSE_WEB_MODULES``, else the package's ``service/vendor`` (a wheel),
    else ``<repository>/device-page-npm/node_modules`` (a checkout):
    :func:`physiopose.service.page_assets.asset_root`."""
    return page_assets.asset_root()


def missing_assets() -> list[str]:
    """The asset files the page needs that are not installed (empty when it can run)."""
    return page_assets.missing(node_modules())


def _missing_page(missing: list[str]) -> str:
    shown = "".join(f"<li><code>{m}</code></li>" for m in missing[:6])
    more = f"<li>… and {len(missing) - 6} more</li>" if len(missing) > 6 else ""
    return (
        "<!doctype html><html lang=en><head><meta charset=utf-8><title>physiopose: page assets missing</title>"
        "</head><body><h1>The device page's assets are not installed</h1>"
        f"<p>The page runs BlazePose in your browser from files this server serves itself, and it cannot find "
        f"them under <code>{node_modules()}</code>:</p><ul>{shown}{more}</ul>"
        "<p>A wheel of physiopose carries them (its build copies them in); a checkout installed in editable mode "
        f"serves them from <code>{NPM_FOLDER}/node_modules</code>: install them there with "
        f"<code>{INSTALL_COMMAND}</code> "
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
        raise HTTPException(404, f"asset not installed: run `{INSTALL_COMMAND}`")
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
