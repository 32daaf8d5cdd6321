"""Loading user code: ``--plugin MODULE`` on the command line and the ``relaxmpc.plugins``
entry-point group, so that methods, relaxations, terms, models, paths and strategies registered
by user code reach every command (``solve``, ``simulate``, ``compare``, ``bench``, ``sweep``).

A plug-in is a module that registers its parts when imported (``relaxmpc.register_method(...)``,
``relaxmpc.register_relaxation(...)``, ``relaxmpc.PATHS.register(...)``, ...); an entry point may
also name a function, which is called with no arguments.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from pathlib import Path

from .errors import InvalidInputError

GROUP = "relaxmpc.plugins"
_LOADED: set = set()


def load_plugin(name: str) -> None:
    """Import a plug-in module by name (or a ``.py`` file path)."""
    if name in _LOADED:
        return
    try:
        if name.endswith(".py"):
            path = Path(name).resolve()
            if not path.is_file():
                raise InvalidInputError("--plugin", f"no such file {name!r}")
            loaded = sys.modules.get(path.stem)
            if loaded is not None and _same_file(getattr(loaded, "__file__", None), path):
                _LOADED.add(name)  # this very file, loaded under another spelling of its path
                return
            if loaded is not None or _importable(path.stem):
                raise InvalidInputError("--plugin", f"{name!r} would shadow the module {path.stem!r} (a plug-in file "
                                                    "is imported under its own name); rename the file")
            spec = importlib.util.spec_from_file_location(path.stem, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[path.stem] = module
            spec.loader.exec_module(module)
        else:
            importlib.import_module(name)
    except InvalidInputError:
        raise
    except ImportError as exc:
        raise InvalidInputError("--plugin", f"cannot import {name!r}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a plug-in that fails must say so in one line
        raise InvalidInputError("--plugin", f"{name!r} failed on import: {type(exc).__name__}: {exc}") from None
    _LOADED.add(name)


def _same_file(a, b: Path) -> bool:
    try:
        return a is not None and Path(a).resolve() == b
    except OSError:
        return False


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def load_entry_points() -> list[str]:
    """Load every installed ``relaxmpc.plugins`` entry point; returns their names. One that fails
    is reported in one line on stderr and skipped: an installed package's broken plug-in does not
    stop the commands that do not need it."""
    names = []
    for ep in importlib.metadata.entry_points(group=GROUP):
        if ep.name in _LOADED:
            continue
        try:
            target = ep.load()
            if callable(target) and not isinstance(target, type):
                target()
        except Exception as exc:  # noqa: BLE001
            text = " ".join(f"{type(exc).__name__}: {exc}".split())[:160]
            print(f"relaxmpc: warning: plug-in entry point {ep.name!r} ({ep.value}) failed and is skipped: {text}",
                  file=sys.stderr)
            _LOADED.add(ep.name)
            continue
        _LOADED.add(ep.name)
        names.append(ep.name)
    return names


def load_plugins(modules=(), entry_points: bool = True) -> None:
    """Load the named plug-in modules (and the installed entry points)."""
    if entry_points:
        load_entry_points()
    for name in modules or ():
        load_plugin(name)
