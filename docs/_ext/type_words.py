"""References the python domain cannot resolve by name:

- a path through a re-export (``relaxmpc.sim.ModelPlant``, ``relaxmpc.instances.load_instance``) is
  resolved to the object's one entry (``relaxmpc.sim.plant.ModelPlant``, ``relaxmpc.load_instance``);
- types in docstrings ("array (N, 2)", "float, optional", ``numpy.ndarray``) are words, not
  references: anything that is not one of relaxmpc's names is rendered as text (the site is built
  offline: NumPy's, SciPy's and Python's names have no inventory to link to).

A ``relaxmpc.*`` target that is none of these still warns (and fails the -W build), so a dead
cross-reference to the toolkit is never hidden."""

import importlib

from docutils import nodes


def _object(path: str):
    parts = path.split(".")
    for cut in range(len(parts) - 1, 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for name in parts[cut:]:
                obj = getattr(obj, name)
        except AttributeError:
            return None
        return obj
    return None


def _candidates(obj, path: str):
    """Paths an object may be documented under: its defining module, or the public name."""
    import relaxmpc

    out = []
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if module and qualname:
        out.append(f"{module}.{qualname}")
        top = qualname.split(".")[0]
        if relaxmpc._WHERE.get(top) == module:
            out.append(f"relaxmpc.{qualname}")
    else:  # a module-level datum (a registry): its public name
        name = path.rsplit(".", 1)[-1]
        if name in relaxmpc._WHERE:
            out.append(f"relaxmpc.{name}")
    return out


def missing_reference(app, env, node, contnode):
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "").lstrip("~")
    if target.startswith("relaxmpc"):
        obj = _object(target)
        if obj is None:
            return None
        import typing

        if isinstance(obj, typing.TypeVar):  # a generic's parameter (Registry[T]): a word
            return nodes.Text(contnode.astext())
        domain = env.get_domain("py")
        for path in _candidates(obj, target):
            if path == target:
                continue
            found = domain.resolve_xref(env, node.get("refdoc", ""), app.builder, node["reftype"], path,
                                        node, contnode)
            if found is not None:
                return found
        return None  # one of ours, documented nowhere: it warns
    if node.get("reftype") in ("class", "obj", "data"):
        return nodes.Text(contnode.astext())
    return None


def setup(app):
    app.connect("missing-reference", missing_reference)
    return {"parallel_read_safe": True}
