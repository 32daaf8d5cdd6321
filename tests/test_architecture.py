"""The house's layering, read from the source: no import cycle between relaxmpc's modules at import
time, and the problem layer (relaxmpc.modelling) imports no compiled kernel, at any depth of a
function."""
import ast
from pathlib import Path

import relaxmpc

PACKAGE = Path(relaxmpc.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """relaxmpc modules imported by one file; with top_level_only, only the imports that run when the
    module is imported (not inside functions, not under ``if TYPE_CHECKING``)."""
    module = _module_name(path)
    tree = ast.parse(path.read_text())
    found: set[str] = set()

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            inside = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if top_level_only and inside:
                continue
            if isinstance(child, ast.Import):
                found.update(a.name for a in child.names if a.name.startswith("relaxmpc"))
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(module, path.name == "__init__.py", child)
                if target.startswith("relaxmpc"):
                    found.add(target)
                    found.update(f"{target}.{a.name}" for a in child.names)
            visit(child, inside)

    visit(tree, False)
    return found


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    files = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {name: {m for m in _imports(path, top_level_only) if m in files and m != name}
            for name, path in files.items()}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(node):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            # a package's __init__ importing its own submodules is how packages are built, not a cycle
            if node.startswith(nxt + ".") or nxt.startswith(node + "."):
                continue
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := dfs(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := dfs(node)):
            return found
    return None


def test_the_graph_is_read_from_real_imports():
    graph = _graph(top_level_only=False)
    assert "relaxmpc.modelling.terms" in graph["relaxmpc.modelling.problems"]
    assert any(m.startswith("relaxmpc.kernels") for m in graph["relaxmpc.evaluation.program"])
    # the checker finds a planted cycle
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_no_import_cycle_at_import_time():
    assert _cycle(_graph(top_level_only=True)) is None


def test_the_problem_layer_imports_no_kernel():
    graph = _graph(top_level_only=False)
    offenders = {name: sorted(m for m in deps if m.startswith("relaxmpc.kernels"))
                 for name, deps in graph.items() if name.startswith("relaxmpc.modelling")}
    assert not {k: v for k, v in offenders.items() if v}
