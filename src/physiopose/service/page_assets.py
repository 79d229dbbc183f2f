"""The device page's npm files: which ones, their SHA-256, and where they are found.

The page itself (``static/``) and these files are served by :mod:`physiopose.service.routers.device_page`.
This module imports nothing but the standard library, because the build (``setup.py``) runs it to copy these
files from ``device-page-npm/node_modules`` into the package (``physiopose/service/vendor/``, package data of the
wheel) and to check them against the hashes below; a different npm release than
``device-page-npm/package-lock.json`` pins fails the build instead of shipping a page that was not tested with it.

Where :func:`asset_root` finds them, in this order:

1. ``$PHYSIOPOSE_WEB_MODULES`` (a ``node_modules`` folder of your own);
2. ``physiopose/service/vendor/`` beside this file: an installed wheel (or a non-editable ``pip install .``);
3. ``<repository>/device-page-npm/node_modules``: a checkout after ``npm ci --prefix device-page-npm`` (an
   editable install).

The first folder that exists is used (an existing folder that lacks files is reported by the page's 503 and
:func:`missing`, not passed over silently).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

ENV_MODULES = "PHYSIOPOSE_WEB_MODULES"
VENDOR = Path(__file__).resolve().parent / "vendor"
NPM_FOLDER = "device-page-npm"
"""The repository's npm folder (``package.json``, ``package-lock.json``) that pins the page's npm packages."""
INSTALL_COMMAND = f"npm ci --prefix {NPM_FOLDER}"
"""What installs them in a checkout (Node.js and npm needed)."""
REPO_MODULES = Path(__file__).resolve().parents[3] / NPM_FOLDER / "node_modules"

POSE_FILES = (
    "pose.js",
    "pose_solution_packed_assets_loader.js",
    "pose_solution_packed_assets.data",
    "pose_solution_simd_wasm_bin.js",
    "pose_solution_simd_wasm_bin.wasm",
    "pose_solution_simd_wasm_bin.data",
    "pose_solution_wasm_bin.js",
    "pose_solution_wasm_bin.wasm",
    "pose_web.binarypb",
    "pose_landmark_lite.tflite",
    "pose_landmark_full.tflite",
    "pose_landmark_heavy.tflite",
)
"""The files of ``@mediapipe/pose`` the page may load (every file of the package but its README and typings)."""
THREE_FILES = ("build/three.module.js", "examples/jsm/controls/OrbitControls.js")
"""The two modules of ``three`` the page imports (not the package's other 30 MB)."""

_POSE_SHA256 = {
    "pose.js": "fcb703afcce65d0a1c540f6a70c3bb45fc84521498c21a9d4160265dde648ab4",
    "pose_solution_packed_assets_loader.js": "d7aa29b7d8e11b5c97a58d719e982dd15c2de72995d95112d60492b854840a36",
    "pose_solution_packed_assets.data": "a63c614bef30d35947f13be361820b1e4e3bec9cfeebf4d11216a18373108e85",
    "pose_solution_simd_wasm_bin.js": "3983d1dca31d945d81abb70b18dd61f28ef4736e112463d7cfb1cbadef588127",
    "pose_solution_simd_wasm_bin.wasm": "195a929430e2ce130b3efb82e64ba27c8e68cb0f6bad870b715688060ea6f7e2",
    "pose_solution_simd_wasm_bin.data": "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855",
    "pose_solution_wasm_bin.js": "3fcfd9574a04fcf4a0b9271b9b4429c6b9a70278300a5e54c45ddf2001e41422",
    "pose_solution_wasm_bin.wasm": "a5589369289e1f1e007c106e8ffb26e85a5be762c6db9551ed36213f8f58378d",
    "pose_web.binarypb": "dc8efd1c2d62007b34278467407fda5f70847f41310e0e39f0f59fc17b1d01f7",
    "pose_landmark_lite.tflite": "f17bfbecadb61c3be1baa8b8d851cc6619c870a87167b32848ad20db306b9d61",
    "pose_landmark_full.tflite": "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f",
    "pose_landmark_heavy.tflite": "59e42d71bcd44cbdbabc419f0ff76686595fd265419566bd4009ef703ea8e1fe",
}
_THREE_SHA256 = {
    "build/three.module.js": "ce1fa418de16a19495a9f72495580e3015d7745c296d3ce0485897f902ddedfb",
    "examples/jsm/controls/OrbitControls.js": "80efaadea4f8a636a65fb0bd08bfef62f3d93a0bb94e2e7500f23176c5c07f4e",
}
SHA256 = {f"@mediapipe/pose/{k}": v for k, v in _POSE_SHA256.items()} | {
    f"three/{k}": v for k, v in _THREE_SHA256.items()
}
"""SHA-256 of each file as ``device-page-npm/package-lock.json``'s releases ship it (``@mediapipe/pose`` 0.5.1675469404,
``three`` 0.170.0; the empty ``simd_wasm_bin.data`` is the package's own)."""

FILES = tuple(f"@mediapipe/pose/{f}" for f in POSE_FILES) + tuple(f"three/{f}" for f in THREE_FILES)
"""Every file the page needs, relative to a ``node_modules`` folder."""


def asset_root() -> Path:
    """The folder the page's files are served from (module docstring: environment, package data, checkout)."""
    env = os.environ.get(ENV_MODULES)
    if env:
        return Path(env)
    if VENDOR.is_dir():
        return VENDOR
    return REPO_MODULES


def missing(root: Path | None = None) -> list[str]:
    """The files of :data:`FILES` that are not under ``root`` (default :func:`asset_root`)."""
    base = asset_root() if root is None else root
    return [n for n in FILES if not (base / n).is_file()]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def vendor(node_modules: Path, target: Path) -> list[Path]:
    """Copy :data:`FILES` from ``node_modules`` to ``target`` (same relative paths), each checked against
    :data:`SHA256` first. Raises FileNotFoundError naming the missing files, ValueError naming one that differs."""
    import shutil

    absent = missing(node_modules)
    if absent:
        raise FileNotFoundError(f"{node_modules} lacks the device page's files {absent}: run `{INSTALL_COMMAND}`")
    for name in FILES:
        got = sha256_file(node_modules / name)
        if got != SHA256[name]:
            raise ValueError(
                f"{node_modules / name}: SHA-256 {got} is not the pinned release's {SHA256[name]} "
                f"({NPM_FOLDER}/package-lock.json and physiopose.service.page_assets.SHA256 disagree)"
            )
    written = []
    for name in FILES:
        dst = target / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(node_modules / name, dst)
        written.append(dst)
    return written
