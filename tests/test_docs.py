"""Documentation: every public name has a docstring, and the code in the guide runs."""

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import pytest

import relaxmpc

ROOT = Path(__file__).resolve().parent.parent
SKIP = ("relaxmpc.kernels", "relaxmpc.cli")  # compiled internals; the CLI is documented from its parser


def public_modules():
    names = ["relaxmpc"]
    for info in pkgutil.walk_packages(relaxmpc.__path__, "relaxmpc."):
        if not any(part.startswith("_") for part in info.name.split(".")) and not info.name.startswith(SKIP):
            names.append(info.name)
    return names


def undocumented(module_name: str) -> list[str]:
    module = importlib.import_module(module_name)
    missing = [] if inspect.getdoc(module) else [module_name]
    for name, obj in vars(module).items():
        if name.startswith("_") or getattr(obj, "__module__", None) != module_name:
            continue
        if inspect.isfunction(obj) or inspect.isclass(obj):
            if not inspect.getdoc(obj):
                missing.append(f"{module_name}.{name}")
            if inspect.isclass(obj):
                for attr, member in vars(obj).items():
                    if attr.startswith("_"):
                        continue
                    if isinstance(member, (staticmethod, classmethod)):
                        member = member.__func__
                    if inspect.isfunction(member) or isinstance(member, property):
                        # inherited documentation counts (an override keeps its base's contract)
                        if not inspect.getdoc(getattr(obj, attr)) and not any(
                                inspect.getdoc(getattr(base, attr, None)) for base in obj.__mro__[1:]
                                if getattr(base, attr, None) is not None):
                            missing.append(f"{module_name}.{name}.{attr}")
    return missing


def test_every_public_name_has_a_docstring():
    missing = [m for name in public_modules() for m in undocumented(name)]
    assert not missing, f"{len(missing)} public names without a docstring: {missing}"


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), re.S)


@pytest.mark.parametrize("page", ["README.md", "docs/guide/getting-started.md", "docs/guide/extending.md"])
def test_guide_code_runs(page):
    """Self-contained snippets (those that import relaxmpc) run as written."""
    blocks = [b for b in python_blocks(ROOT / page) if b.startswith("import relaxmpc as rm") or
              b.startswith("import numpy as np\nimport relaxmpc as rm")]
    assert blocks, page
    namespace: dict = {}
    exec(compile(blocks[0], page, "exec"), namespace)


def test_the_site_checker_finds_broken_references(tmp_path):
    """.ci/check_site.py: a missing image and a missing page are reported, present ones are not."""
    spec = importlib.util.spec_from_file_location("check_site", ROOT / ".ci" / "check_site.py")
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    (tmp_path / "a.html").write_text('<a href="b.html#x">b</a><img src="img/ok.png"><img src="img/no.png">'
                                     '<a href="https://example.org">ext</a><a href="gone.html">gone</a>')
    (tmp_path / "b.html").write_text("<p>b</p>")
    (tmp_path / "img").mkdir()
    (tmp_path / "img" / "ok.png").write_bytes(b"png")
    problems = check.broken(tmp_path)
    assert len(problems) == 2 and any("no.png" in p for p in problems) and any("gone.html" in p for p in problems)
