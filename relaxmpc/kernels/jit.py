"""The one place the kernels get Numba from: ``njit`` with an on-disk cache of the compiled code,
keyed by the kernels' sources as a whole.

Numba's own cache checks only the file of the function it compiled, while a compiled caller
embeds its callees from other files: after an update, a stale caller would run old callees.
Here every kernel is cached under a directory named by a hash of all kernel sources (and of the
Numba and Python versions), so any change recompiles everything, once per machine. The cache
lives where the installed package can write (``relaxmpc/kernels/__pycache__``), else in the
user cache (``$XDG_CACHE_HOME/relaxmpc`` or ``~/.cache/relaxmpc``), or where
``RELAXMPC_CACHE_DIR`` says; pool and Dask workers on the machine share it. With no writable
place the kernels are compiled in each process (a warning says so once).
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
from pathlib import Path

KERNELS = Path(__file__).resolve().parent
_ROOT: Path | None | bool = False  # False: not resolved yet


def sources_hash() -> str:
    """A hash of every kernel source file, the Numba and the Python versions."""
    digest = hashlib.sha256()
    for path in sorted(KERNELS.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    try:
        import numba

        digest.update(numba.__version__.encode())
    except ImportError:  # pragma: no cover
        pass
    digest.update(sys.version.encode())
    return digest.hexdigest()[:16]


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
        return True
    except OSError:
        return False


def cache_root() -> Path | None:
    """The directory of this version's compiled kernels (None: nowhere writable)."""
    global _ROOT
    if _ROOT is not False:
        return _ROOT
    key = sources_hash()
    candidates = []
    if os.environ.get("RELAXMPC_CACHE_DIR"):
        candidates.append(Path(os.environ["RELAXMPC_CACHE_DIR"]))
    candidates.append(KERNELS / "__pycache__" / "numba")
    xdg = os.environ.get("XDG_CACHE_HOME")
    try:
        user = Path(xdg) if xdg else Path.home() / ".cache"
    except (RuntimeError, KeyError):  # no home directory
        user = None
    if user is not None:
        candidates.append(user / "relaxmpc")
    _ROOT = None
    for base in candidates:
        if _writable(base / key):
            _ROOT = base / key
            break
    if _ROOT is None:
        import warnings

        warnings.warn("relaxmpc: no writable place for the compiled kernels (package folder, user cache, "
                      "RELAXMPC_CACHE_DIR): they are compiled in every process", RuntimeWarning, stacklevel=2)
    return _ROOT


def _install_locator() -> bool:
    """Put relaxmpc's cache locator first in Numba's list (it answers for the kernels only)."""
    try:
        from numba.core import caching
    except ImportError:  # pragma: no cover
        return False
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    base = getattr(caching, "_CacheLocator", None)
    mixin = getattr(caching, "_SourceFileBackedLocatorMixin", None)
    if impl is None or base is None or mixin is None or not hasattr(impl, "_locator_classes"):
        return False

    class KernelCacheLocator(mixin, base):
        """Numba cache locator for relaxmpc's kernels: one directory per kernel-sources hash."""

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(cache_root() / Path(py_file).stem)

        def get_cache_path(self):
            return self._cache_path

        def get_source_stamp(self):
            return sources_hash()

        @classmethod
        def from_function(cls, py_func, py_file):
            try:
                inside = Path(py_file).resolve().parent == KERNELS
            except (OSError, TypeError):
                return None
            if not inside or cache_root() is None:
                return None
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:
                return None
            return self

    if not any(getattr(c, "__name__", "") == "KernelCacheLocator" for c in impl._locator_classes):
        impl._locator_classes.insert(0, KernelCacheLocator)
    return True


try:
    from numba import njit as _njit
except ImportError:  # pragma: no cover - numba is a dependency
    _njit = None
else:
    _install_locator()


def njit(*args, **kwargs):
    """``numba.njit(cache=True, error_model="numpy", ...)``; the identity without Numba."""
    if _njit is None:
        if args and callable(args[0]):
            return args[0]
        return lambda f: f
    kwargs.setdefault("cache", True)
    # divisions are guarded where they can meet zero; numpy's error model emits no exception
    # paths for them (less code to compile, the same results)
    kwargs.setdefault("error_model", "numpy")
    if args and callable(args[0]):
        return _njit(**kwargs)(args[0])
    return _njit(*args, **kwargs)


def compiled(marker: str) -> bool:
    """Whether this version's kernels were compiled here before (the marker of a finished
    compile of ``marker``)."""
    root = cache_root()
    return root is not None and (root / f"{marker}.done").exists()


_MARKED: set = set()


def mark_compiled(marker: str) -> None:
    """Record that ``marker``'s kernels are compiled and cached (once per process)."""
    if marker in _MARKED:
        return
    _MARKED.add(marker)
    root = cache_root()
    if root is not None and not (root / f"{marker}.done").exists():
        try:
            (root / f"{marker}.done").write_text("ok\n")
        except OSError:
            pass


_ANNOUNCED: set = set()


def announce(marker: str, what: str, seconds: str) -> None:
    """Print one line the first time ``marker``'s kernels compile on this machine."""
    if marker in _ANNOUNCED or compiled(marker):
        return
    _ANNOUNCED.add(marker)
    where = cache_root()
    print(f"relaxmpc: compiling {what} for this machine (once, about {seconds}; cached in "
          f"{where if where else 'no folder: every process'})", file=sys.stderr, flush=True)
