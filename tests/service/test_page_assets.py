"""Where the device page's npm files are found (physiopose.service.page_assets) and the build's copy of them."""

from __future__ import annotations

import ast
import shutil
import sys
from pathlib import Path

import pytest

from physiopose.service import page_assets as assets


@pytest.fixture
def places(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """An environment folder, a package ``vendor`` folder and a checkout's ``node_modules``, all empty."""
    p = {k: tmp_path / k for k in ("env", "vendor", "repo")}
    monkeypatch.delenv(assets.ENV_MODULES, raising=False)
    monkeypatch.setattr(assets, "VENDOR", p["vendor"])
    monkeypatch.setattr(assets, "REPO_MODULES", p["repo"])
    return p


def test_the_checkout_is_the_last_resort(places: dict[str, Path]) -> None:
    assert assets.asset_root() == places["repo"]


def test_the_package_copy_comes_before_the_checkout(places: dict[str, Path]) -> None:
    places["vendor"].mkdir()
    places["repo"].mkdir()
    assert assets.asset_root() == places["vendor"]


def test_the_environment_comes_first(places: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    places["vendor"].mkdir()
    monkeypatch.setenv(assets.ENV_MODULES, str(places["env"]))
    assert assets.asset_root() == places["env"]


def test_missing_names_every_absent_file(places: dict[str, Path]) -> None:
    assert assets.missing() == list(assets.FILES)
    f = places["repo"] / "three" / "build" / "three.module.js"
    f.parent.mkdir(parents=True)
    f.write_text("x")
    assert assets.missing() == [n for n in assets.FILES if n != "three/build/three.module.js"]


def test_every_file_has_a_pinned_hash() -> None:
    assert sorted(assets.SHA256) == sorted(assets.FILES) and len(assets.FILES) == 14
    assert all(len(h) == 64 and set(h) <= set("0123456789abcdef") for h in assets.SHA256.values())


def _installed_root() -> Path:
    root = assets.asset_root()
    if assets.missing(root):
        pytest.skip(f"the device page's npm files are not installed under {root} ({assets.INSTALL_COMMAND})")
    return root


def test_vendor_copies_the_checked_files(tmp_path: Path) -> None:
    root = _installed_root()
    written = assets.vendor(root, tmp_path / "out")
    assert sorted(p.relative_to(tmp_path / "out").as_posix() for p in written) == sorted(assets.FILES)
    for name in assets.FILES:
        assert assets.sha256_file(tmp_path / "out" / name) == assets.SHA256[name]


def test_vendor_refuses_a_file_of_another_release(tmp_path: Path) -> None:
    root = _installed_root()
    fake = tmp_path / "node_modules"
    for name in assets.FILES:
        (fake / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(root / name, fake / name)
    (fake / "@mediapipe/pose/pose.js").write_text("// another release\n")
    with pytest.raises(ValueError, match=r"pose\.js: SHA-256 .* is not the pinned release's"):
        assets.vendor(fake, tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing copied before every file is checked


def test_vendor_refuses_an_incomplete_folder(tmp_path: Path) -> None:
    (tmp_path / "node_modules").mkdir()
    with pytest.raises(FileNotFoundError, match=r"npm ci --prefix device-page-npm"):
        assets.vendor(tmp_path / "node_modules", tmp_path / "out")


def test_the_builds_asset_helper_needs_only_the_standard_library() -> None:
    path = Path(assets.__file__)
    imported = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
        elif isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
    assert imported and imported <= set(sys.stdlib_module_names) | {"__future__"}, imported
