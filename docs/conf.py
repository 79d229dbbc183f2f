"""Sphinx configuration of physiopose's documentation site: the Markdown pages of docs/ (myst-parser) and an API
reference generated from the package's docstrings (autodoc, autosummary, napoleon for their Google-style
``Args:``/``Returns:`` sections).

Build (warnings are errors, as in ``.ci/run``)::

    pip install ".[docs]"
    sphinx-build -W --keep-going -b html docs build/docs

The API pages are generated at each build (``docs/api/``, not committed) from the installed package: a module
added to physiopose appears in the reference without editing anything here.
"""

from __future__ import annotations

from sphinx.ext.napoleon.docstring import GoogleDocstring

import physiopose

project = "physiopose"
author = "physiopose contributors"
copyright = "2026, physiopose contributors"
release = physiopose.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
templates_path = ["_templates"]
exclude_patterns = ["_build"]

# myst-parser: `#heading` anchors of the Markdown pages resolve (docs/SERVICE.md#binary-frames, ...)
myst_heading_anchors = 4
myst_enable_extensions = ["colon_fence"]

# autodoc / autosummary: one page per module, every public member with its docstring, in source order
autosummary_generate = True
autosummary_imported_members = False
autodoc_member_order = "bysource"
autodoc_typehints = "description"
# a class's docstring is its own: not SQLAlchemy's, pydantic's or FastAPI's (whose Sphinx labels do not exist here)
autodoc_inherit_docstrings = False
# ignore-module-all: each object is documented once, in the module that defines it (not again where a package
# re-exports it in __all__: physiopose.Camera is physiopose.engine.camera.Camera)
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}
add_module_names = False

# napoleon: the docstrings' Google-style sections only (Args:, Returns:, Raises:)
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False


def _attribute_docstring_as_written(self: GoogleDocstring) -> list[str]:
    """Napoleon reads an attribute docstring's first line ``X: text`` as "of type X". physiopose's attribute
    docstrings put a symbol or a shape there (``w_W: world-likeness``, ``(T, 33, 3) ...``), not a type: they are
    parsed as any other docstring (its sections still recognised), the type coming from the annotation."""
    return type(self)(self._consume_to_end(), self._config).lines()


GoogleDocstring._parse_attribute_docstring = _attribute_docstring_as_written  # type: ignore[method-assign]

html_theme = "alabaster"
html_title = f"physiopose {release}"
