"""The build's one step beyond pyproject.toml: the device page's npm files into the wheel.

``physiopose serve`` serves a page that runs BlazePose in the browser from files of the npm packages
``@mediapipe/pose`` and ``three`` (pinned by ``device-page-npm/package-lock.json``). They are not committed; this
build step copies the 14 files the page loads (not the 80 MB of ``node_modules``) into
``physiopose/service/vendor/`` of the build, after checking each against its SHA-256 in
``physiopose/service/page_assets.py``. When ``device-page-npm/node_modules`` is absent (a fresh checkout, or the
sdist) it runs ``npm ci --prefix device-page-npm`` first, so building needs Node.js and npm
(``PHYSIOPOSE_SKIP_WEB_ASSETS=1`` builds without the page's files: ``serve`` then answers 503 at ``/``, naming
them). An editable install skips the copy: the checkout's ``device-page-npm/node_modules`` is served directly.
"""

from __future__ import annotations

import os
import runpy
import shutil
import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent


class build_py_with_web_assets(build_py):  # noqa: N801 - setuptools' command naming
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False) or os.environ.get("PHYSIOPOSE_SKIP_WEB_ASSETS") == "1":
            return
        # (run as a file: importing physiopose.service here would need the package's dependencies)
        assets = runpy.run_path(str(HERE / "src" / "physiopose" / "service" / "page_assets.py"))
        folder = HERE / assets["NPM_FOLDER"]
        modules = folder / "node_modules"
        if assets["missing"](modules):
            npm = shutil.which("npm")
            if npm is None:
                raise SystemExit(
                    "building physiopose needs the device page's npm files: install Node.js and npm (or run "
                    f"`{assets['INSTALL_COMMAND']}` elsewhere and copy {assets['NPM_FOLDER']}/node_modules here), "
                    "or set PHYSIOPOSE_SKIP_WEB_ASSETS=1 to build without them"
                )
            subprocess.run([npm, "ci", "--prefix", str(folder), "--no-audit", "--no-fund"], check=True)
        target = Path(self.build_lib) / "physiopose" / "service" / "vendor"
        if target.exists():
            shutil.rmtree(target)
        assets["vendor"](modules, target)


setup(cmdclass={"build_py": build_py_with_web_assets})
