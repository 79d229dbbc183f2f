"""The 0.2 layout's module paths (physiopose._moved): still importable, as the new modules themselves, with a
DeprecationWarning that names the new path."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

from physiopose._moved import MOVED


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_imports_the_new_module_and_warns(old):
    code = (
        "import importlib, warnings\n"
        "warnings.simplefilter('error', DeprecationWarning)\n"
        f"try:\n    importlib.import_module({old!r})\nexcept DeprecationWarning as e:\n    print('WARN', e)\n"
        "warnings.simplefilter('ignore', DeprecationWarning)\n"
        f"print(importlib.import_module({old!r}) is importlib.import_module({MOVED[old]!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0] == f"WARN {old} moved to {MOVED[old]}; the old path will be removed in a future release"
    assert out[1] == "True"


def test_from_imports_of_an_old_path_give_the_same_objects():
    with pytest.warns(DeprecationWarning, match="physiopose.pipeline moved to physiopose.engine.pipeline"):
        sys.modules.pop("physiopose.pipeline", None)
        from physiopose.pipeline import Refiner
    assert Refiner is importlib.import_module("physiopose.engine.pipeline").Refiner


def test_an_old_module_is_an_attribute_of_the_package():
    import physiopose

    with pytest.warns(DeprecationWarning, match="physiopose.skeleton moved"):
        sys.modules.pop("physiopose.skeleton", None)
        physiopose.__dict__.pop("skeleton", None)
        assert physiopose.skeleton.BONE_TYPES is importlib.import_module("physiopose.engine.skeleton").BONE_TYPES


def test_a_name_that_never_existed_is_still_an_attribute_error():
    import physiopose

    with pytest.raises(AttributeError, match="has no attribute 'nonexistent'"):
        _ = physiopose.nonexistent
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("physiopose.nonexistent")
