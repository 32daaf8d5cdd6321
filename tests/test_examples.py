"""The worked examples run (short versions) and use the public API only: no name starting with
an underscore is imported or read from relaxmpc, and nothing is patched."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parent.parent / "examples").glob("[0-9][0-9]_*.py"))
PLUGINS = sorted((Path(__file__).resolve().parent.parent / "examples" / "plugins").glob("*.py"))


def private_uses(path: Path) -> list[str]:
    """Imports of private relaxmpc modules or names, attributes starting with '_' on anything, and
    assignments to relaxmpc attributes (monkeypatching)."""
    tree = ast.parse(path.read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("relaxmpc"):
            if any(part.startswith("_") for part in node.module.split(".")):
                found.append(f"from {node.module}")
            found += [f"import {a.name}" for a in node.names if a.name.startswith("_")]
        elif isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name.startswith("relaxmpc") and "._" in a.name]
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            found.append(f".{node.attr}")
        elif isinstance(node, ast.Assign):
            for target in node.targets:
                if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) and \
                        target.value.id in ("rm", "relaxmpc"):
                    found.append(f"assignment to {target.value.id}.{target.attr}")
    return found


@pytest.mark.parametrize("path", EXAMPLES + PLUGINS, ids=lambda p: p.name)
def test_example_uses_public_names_only(path):
    assert private_uses(path) == []


@pytest.mark.study  # each example end to end in its own process
@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(path, tmp_path):
    env = {**os.environ, "RELAXMPC_EXAMPLES_QUICK": "1", "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip()
