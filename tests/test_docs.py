"""Docs that cannot drift: every dotted ``physiopose.…`` reference resolves, every documented import works.

Scanned: README.md, docs/*.md, and every docstring of the installed package (module, class, function and
attribute docstrings: each string statement of its source files). A reference ``physiopose.a.b.C.d`` resolves when
the longest importable prefix is a module and the rest is a chain of attributes (a dataclass or NamedTuple field
without a default, which is no class attribute, counts as one). Module paths of the 0.2 layout
(:data:`physiopose._moved.MOVED`) still import, but the docs must name the new ones.

Every import statement in a ``python`` code block of README.md and docs/*.md is executed.

The documentation site (docs/conf.py) is built by ``.ci/run`` with warnings as errors; this test needs no Sphinx.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import importlib.util
import re
import warnings
from pathlib import Path

import pytest

import physiopose
from physiopose._moved import MOVED

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(physiopose.__file__).resolve().parent
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# `physiopose` then dotted identifiers; not preceded by a character that makes it part of a host name, a path or a
# longer word (`api.physiopose.org`, `src/physiopose`, `physiopose-model-heavy`, `PHYSIOPOSE_…`).
_REF = re.compile(r"(?<![\w./@-])physiopose(?:\.[A-Za-z_]\w*)+")
# a `.py`/`.md`/... file name is a file, not a dotted reference (`physiopose.engine.step.py` is not written, but a
# file `physiopose.toml` could be)
_FILE_SUFFIXES = {"py", "md", "toml", "json", "npz", "txt", "csv", "html", "yaml", "yml", "cfg", "ini"}


def _doc_texts() -> list[tuple[str, int, str]]:
    """(where, line, text) of every Markdown line of README.md and docs/*.md."""
    out = []
    for path in DOC_FILES:
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            out.append((str(path.relative_to(ROOT)), i, line))
    return out


def _format_names() -> set[str]:
    """The file-format names the package writes (``CSV_META_FORMAT = "physiopose.landmarks_meta"``, ...): dotted,
    but not Python references."""
    names = set()
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Assign)
                and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name)
                and node.targets[0].id.endswith("_FORMAT")
                and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)
            ):
                names.add(node.value.value)
    return names


FORMAT_NAMES = _format_names()


def _docstring_texts() -> list[tuple[str, int, str]]:
    """(where, line, text) of every string statement (docstrings, attribute docstrings) of the package's source."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)
            ):
                for k, line in enumerate(node.value.value.splitlines()):
                    out.append((f"physiopose/{path.relative_to(PACKAGE)}", node.lineno + k, line))
    return out


def _references(texts: list[tuple[str, int, str]]) -> dict[str, list[str]]:
    """Dotted reference → the places (file:line) that name it."""
    refs: dict[str, list[str]] = {}
    for where, line, text in texts:
        for m in _REF.finditer(text):
            ref = m.group(0)
            if ref.rsplit(".", 1)[-1] in _FILE_SUFFIXES or ref in FORMAT_NAMES:
                continue
            refs.setdefault(ref, []).append(f"{where}:{line}")
    return refs


def _has_attribute(obj: object, name: str) -> tuple[bool, object]:
    """``getattr``, or a field declared on a class without a default (dataclass, NamedTuple, annotations)."""
    try:
        return True, getattr(obj, name)
    except AttributeError:
        pass
    if isinstance(obj, type):
        if dataclasses.is_dataclass(obj) and name in {f.name for f in dataclasses.fields(obj)}:
            return True, None
        for klass in obj.__mro__:
            if name in getattr(klass, "__annotations__", {}) or name in getattr(klass, "_fields", ()):
                return True, None
    return False, None


def resolve(ref: str) -> str | None:
    """None if ``ref`` resolves, else why not."""
    parts = ref.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        if parts[i - 1] == "__main__":
            if importlib.util.find_spec(name) is None:
                return f"no module {name}"
            obj: object = None
            break
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                obj = importlib.import_module(name)
            break
        except ModuleNotFoundError as e:
            if e.name is not None and not e.name.startswith("physiopose"):
                # the module exists but needs an optional dependency that is not installed here (torch)
                if importlib.util.find_spec(name) is not None:
                    return None
            continue
    else:
        return "not importable"
    for attr in parts[i:]:
        if obj is None:
            return f"{name} has no attribute {attr}"
        ok, obj = _has_attribute(obj, attr)
        if not ok:
            return f"{name} has no attribute {attr}"
        name = f"{name}.{attr}"
    return None


def _old_path(ref: str) -> str | None:
    """The 0.2 module path ``ref`` starts with, if any."""
    for old in MOVED:
        if ref == old or ref.startswith(old + "."):
            return old
    return None


DOC_REFS = _references(_doc_texts())
# The modules that keep the 0.2 paths importable (physiopose._moved and the package's __getattr__) name them.
_OLD_PATHS_EXPLAINED_IN = ("physiopose/_moved.py:", "physiopose/__init__.py:")
DOCSTRING_REFS = _references(_docstring_texts())


def test_the_scan_finds_references():
    # the scan itself works: the README names the engine's modules, the docstrings cite each other
    assert "physiopose.engine.pipeline" in DOC_REFS
    assert len(DOCSTRING_REFS) > 50
    assert {"physiopose.landmarks_meta", "physiopose.bone_ratios"} <= FORMAT_NAMES


def test_resolve_rejects_what_does_not_exist():
    assert resolve("physiopose.engine.step.inclination_dirs") is None
    assert resolve("physiopose.io.LandmarkSequence.visibility") is None  # a dataclass field without a default
    assert resolve("physiopose.engine.config.inclination_dirs") is not None
    assert resolve("physiopose.engine.step._agreed_change") is not None
    assert resolve("physiopose.no_such_module") is not None
    assert _old_path("physiopose.pipeline.Refiner") == "physiopose.pipeline"
    assert _old_path("physiopose.engine.pipeline.Refiner") is None


@pytest.mark.parametrize("ref", sorted(DOC_REFS))
def test_documented_reference_resolves(ref):
    where = ", ".join(DOC_REFS[ref][:5])
    old = _old_path(ref)
    assert old is None, f"{ref} ({where}) is a 0.2 path: name {MOVED[old]} instead"
    why = resolve(ref)
    assert why is None, f"{ref} ({where}): {why}"


@pytest.mark.parametrize("ref", sorted(DOCSTRING_REFS))
def test_docstring_reference_resolves(ref):
    elsewhere = [p for p in DOCSTRING_REFS[ref] if not p.startswith(_OLD_PATHS_EXPLAINED_IN)]
    old = _old_path(ref)
    assert old is None or not elsewhere, f"{ref} ({', '.join(elsewhere[:5])}) is a 0.2 path: name {MOVED[old]} instead"
    where = ", ".join(DOCSTRING_REFS[ref][:5])
    why = resolve(ref)
    assert why is None, f"{ref} ({where}): {why}"


_FENCE = re.compile(r"^```\s*python\s*$(.*?)^```\s*$", re.MULTILINE | re.DOTALL)
_IMPORT_START = re.compile(r"^(?:import\s+[\w.]+|from\s+[\w.]+\s+import\s)")


def _import_statements(code: str) -> list[str]:
    """The import statements of a code block that need not be valid Python as a whole (the docs' sketches)."""
    lines = code.splitlines()
    out = []
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        if _IMPORT_START.match(line):
            stmt = line.split("#", 1)[0].rstrip()
            while stmt.count("(") > stmt.count(")") or stmt.endswith("\\"):
                i += 1
                stmt = stmt.rstrip("\\") + " " + lines[i].split("#", 1)[0].strip()
            out.append(stmt)
        i += 1
    return out


def _documented_imports() -> list[tuple[str, str]]:
    out = []
    for path in DOC_FILES:
        text = path.read_text(encoding="utf-8")
        for m in _FENCE.finditer(text):
            line = text[: m.start()].count("\n") + 1
            for stmt in _import_statements(m.group(1)):
                out.append((f"{path.relative_to(ROOT)}:{line}", stmt))
    return out


DOC_IMPORTS = _documented_imports()


def test_the_readme_example_is_found():
    assert ("import physiopose as pp") in {stmt for _, stmt in DOC_IMPORTS}


def test_the_readme_example_runs():
    """The README's Python example is complete (a synthetic person, no data to fetch): it runs as written."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = [m.group(1) for m in _FENCE.finditer(text)]
    assert len(blocks) == 1, "the README has one Python example"
    namespace: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        exec(compile(blocks[0], "README.md", "exec"), namespace)
    res, frame = namespace["res"], namespace["frame"]
    assert res.world.shape == (90, 33, 3) and frame.world.shape == (33, 3)


@pytest.mark.parametrize(("where", "stmt"), DOC_IMPORTS, ids=[f"{w} {s}" for w, s in DOC_IMPORTS])
def test_documented_import_works(where, stmt):
    with warnings.catch_warnings():
        # an old 0.2 path warns: in the docs that is a failure
        warnings.simplefilter("error", DeprecationWarning)
        exec(compile(stmt, where, "exec"), {})
