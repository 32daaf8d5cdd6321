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


GUIDE_PAGES = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").rglob("*.md")
                                    if "_generated" not in p.parts)]
SLOW_PAGES: set = set()  # pages whose blocks take minutes: run with -m study
NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)(e[-+]?\d+)?%?$", re.I)


def guide_blocks(path: Path) -> list[tuple[str, str | None]]:
    """Each ```python block of a page with the ```text block right after it (what it prints)."""
    text = path.read_text()
    return [(m.group(1), m.group(2)) for m in
            re.finditer(r"```python\n(.*?)```\n(?:\s*```text\n(.*?)```)?", text, re.S)]


def _same_token(shown: str, printed: str) -> bool:
    """A printed token matches what the page shows: words exactly; numbers to the digits shown
    (one unit of the last shown digit, or 1 % for numbers shown in %, e, or 3 significant digits)."""
    if shown == printed:
        return True
    if not (NUMBER.match(shown) and NUMBER.match(printed)):
        return False
    a, b = float(shown.rstrip("%")), float(printed.rstrip("%"))
    mantissa = shown.lower().split("e")[0].rstrip("%")
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    if "e" in shown.lower():
        exponent = int(shown.lower().split("e")[1])
        return abs(a - b) <= 10.0 ** (exponent - decimals) * 1.01
    return abs(a - b) <= 10.0 ** (-decimals) * 1.01


def same_output(shown: str, printed: str) -> bool:
    """Whether a block printed what its page shows (token by token, numbers to the shown digits)."""
    want, got = shown.split(), printed.split()
    return len(want) == len(got) and all(_same_token(w, g) for w, g in zip(want, got))


def test_the_output_check_is_strict_where_it_should_be():
    assert same_output("optimal J = 49.0153", "optimal J = 49.0153")
    assert same_output("gap 7e-07", "gap 8e-07") and not same_output("gap 7e-07", "gap 3e-06")
    assert not same_output("optimal J = 49.0153", "optimal J = 49.0161")
    assert not same_output("optimal", "infeasible") and not same_output("1 2", "1 2 3")
    assert same_output("100%", "100%") and same_output("(4, 2, 2)", "(4, 2, 2)")


@pytest.mark.parametrize("page", [pytest.param(p, marks=pytest.mark.study) if p in SLOW_PAGES else p
                                  for p in GUIDE_PAGES])
def test_guide_pages_code_is_complete_and_shown_with_its_output(page, capsys, monkeypatch, tmp_path):
    """Every python block of a guide page runs on its own, in a fresh namespace, and prints what
    the ```text block after it shows; no code line is wider than 88 columns."""
    blocks = guide_blocks(ROOT / page)
    for code, shown in blocks:
        assert max(map(len, code.splitlines()), default=0) <= 88, (page, code)
        assert shown is not None, f"{page}: a python block without the ```text block of its output:\n{code}"
        monkeypatch.chdir(tmp_path)
        from relaxmpc.registry import Registry  # noqa: F401  (a block may register parts: restored below)

        snapshots = _registry_snapshots()
        try:
            exec(compile(code, page, "exec"), {"__name__": "__guide__"})
        finally:
            for registry, snapshot in snapshots:
                registry.restore(snapshot)
        printed = capsys.readouterr().out
        assert same_output(shown, printed), f"{page}: shows\n{shown}\nprints\n{printed}"


def _registry_snapshots():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gallery_reset", ROOT / "docs" / "_ext" / "gallery_reset.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return [(r, r.snapshot()) for r in module._registries()]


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


def test_every_public_name_is_documented_where_users_import_it():
    """The API page documents each ``rm.X`` as ``relaxmpc.X``: cross-references to the top-level
    names resolve."""
    text = (ROOT / "docs" / "api.md").read_text()
    documented = set(re.findall(r"^\.\. auto(?:class|function|data):: relaxmpc\.(\w+)$", text, re.M))
    assert documented == set(relaxmpc._WHERE), set(relaxmpc._WHERE) ^ documented


def test_every_cli_argument_has_help_and_every_command_an_example():
    import argparse

    from relaxmpc.cli import build_parser

    def walk(parser, name):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, p in action.choices.items():
                    yield from walk(p, f"{name} {sub}")
            elif action.dest != "help":
                yield name, action

    parser = build_parser()
    missing = [(n, a.dest) for n, a in walk(parser, "relaxmpc") if not a.help]
    assert not missing
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert all(p.epilog and p.epilog.startswith("example: relaxmpc ") for p in commands.values())
