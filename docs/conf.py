"""Sphinx configuration of the relaxmpc documentation (built by ``.ci/docs OUTDIR``)."""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "docs" / "_ext"))  # gallery_reset
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("RELAXMPC_EXAMPLES_QUICK", "1")  # the gallery runs the examples' short versions

# figures shown in the guide are the committed reproduction's (copied, not duplicated in git)
import shutil  # noqa: E402

STATIC = Path(__file__).resolve().parent / "_static"
STATIC.mkdir(exist_ok=True)
for name in ("fig2_trajectories.png", "fig3_trajectories.png", "sensitivity.png"):
    shutil.copyfile(ROOT / "paper_figs" / name, STATIC / name)
for name in ("scaling.png",):
    shutil.copyfile(ROOT / "benchmarks" / "transient" / name, STATIC / f"transient_{name}")
    shutil.copyfile(ROOT / "benchmarks" / name, STATIC / f"steady_{name}")

project = "relaxmpc"
author = "the relaxmpc developers"
copyright = "2026, the relaxmpc developers"
import relaxmpc  # noqa: E402

release = version = relaxmpc.__version__  # the one version number, defined in relaxmpc/__init__.py

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # MathJax served with the site: math renders without a network
    "sphinx.ext.viewcode",
    "sphinx_gallery.gen_gallery",
    "sphinxarg.ext",
    "myst_parser",
    "spec_links",  # docs/_ext: every "SPEC §N" links to the specification page
    "type_words",  # docs/_ext: type words of docstrings are text; a missing relaxmpc.* target still warns
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "guide/_generated/*", "gallery/*.ipynb", "gallery/*.py.md5", "gallery/*.zip"]

autosummary_generate = True
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True,
                           "ignore-module-all": True}  # each name documented where it is defined
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # types are given, with units and shapes, in the docstrings
autodoc_mock_imports = []
napoleon_numpy_docstring = True
napoleon_google_docstring = False
napoleon_use_rtype = False
napoleon_use_ivar = True  # "Attributes" sections as fields: no second description of dataclass fields
napoleon_use_param = False  # "name (type) -- description": one entry per parameter
napoleon_use_keyword = False
nitpicky = True  # every cross-reference must resolve; nothing is suppressed

sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": "gallery",
    "filename_pattern": r"/\d\d_",
    "ignore_pattern": r"plugins",
    "plot_gallery": True,
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "matplotlib_animations": False,
    "image_scrapers": ("matplotlib",),
    "abort_on_example_error": True,
    # each example runs in a fresh registry state: what an example registers (its own method,
    # relaxation, ...) does not leak into the API reference or the next example
    "reset_modules": ("matplotlib", "gallery_reset.restore_registries"),
    "reset_modules_order": "both",
}

html_theme = "furo"
html_title = f"relaxmpc {release}"
html_static_path = ["_static"]


# ---------------------------------------------------------------------------- generated tables
def _methods_table() -> str:
    """The method registry as a Markdown table: name, what it is, its settings with defaults."""
    import dataclasses

    import relaxmpc as rm

    lines = ["| method | what it is | settings (defaults; the method's presets applied) |", "|---|---|---|"]
    for name in rm.METHODS.names():
        entry = rm.METHODS[name]
        fields = []
        if entry.settings is not None:
            for f in dataclasses.fields(entry.settings):
                default = entry.preset.get(f.name, f.default if f.default is not dataclasses.MISSING else "…")
                fields.append(f"`{f.name}={default!r}`")
        lines.append(f"| `{name}` | {entry.description} | {', '.join(fields)} |")
    return "\n".join(lines) + "\n"


GENERATED = Path(__file__).resolve().parent / "guide" / "_generated"
GENERATED.mkdir(exist_ok=True)
(GENERATED / "methods.md").write_text(_methods_table())


# ---------------------------------------------------------------------------- one entry per object
def _api_objects() -> set:
    """(module, name) of every object the API page documents under its public name."""
    import importlib
    import re

    out = set()
    text = (Path(__file__).parent / "api.md").read_text()
    for path in re.findall(r"^\.\. auto(?:class|function|data):: (relaxmpc[\w.]*)", text, re.M):
        module, _, name = path.rpartition(".")
        obj = getattr(importlib.import_module(module), name)
        out.add((getattr(obj, "__module__", None), getattr(obj, "__qualname__", name)))
    return out


_API = None


def _skip_reexported(app, what, name, obj, skip, options):
    """A module page leaves out the objects the API page documents under their public name: each
    object has one entry, which references by either path reach (autodoc records the defining
    module's path as the entry's canonical name)."""
    global _API
    if _API is None:
        _API = _api_objects()
    if (getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)) in _API:
        return True
    return None


def setup(app):
    # (a dataclass's fields are documented once, in its Attributes section: api.md lists them in
    # :exclude-members:, so that they are not documented again as bare members)
    app.connect("autodoc-skip-member", _skip_reexported)
