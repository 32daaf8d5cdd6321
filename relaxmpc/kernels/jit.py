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

``RELAXMPC_JIT`` chooses when they compile: ``compile`` (the default: on first use, in the
process that needs them), ``background`` (when this version is not compiled here yet, this
process runs the kernels interpreted, the same algorithm in plain Python, while a background
process compiles them for the next ones; what ``relaxmpc solve`` does) or ``off`` (always
interpreted). The choice is made once per process, before the first kernel module loads.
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


MODES = ("compile", "background", "off")
_MODE = os.environ.get("RELAXMPC_JIT", "compile")
_INTERPRETED = _MODE == "off"


def _kernels_loaded() -> bool:
    return any(name.startswith("relaxmpc.kernels.") and name != __name__ for name in sys.modules)


def interpreted() -> bool:
    """Whether this process runs the kernels as plain Python."""
    return _INTERPRETED or _njit is None


def prefer_background_compile(marker: str = "scp") -> bool:
    """For short commands: when ``marker``'s kernels are not compiled on this machine, run them
    interpreted in this process and compile them in a background process (once; a second
    command meanwhile does not start another). Returns whether this process runs interpreted.
    Does nothing when a kernel module is already loaded or ``RELAXMPC_JIT`` is ``compile`` or
    ``off`` by choice of the user."""
    global _INTERPRETED
    if _njit is None or _INTERPRETED:
        return True
    chosen = os.environ.get("RELAXMPC_JIT")
    if chosen == "compile" or _kernels_loaded() or compiled(marker):
        return False
    root = cache_root()
    if root is None:
        return False
    _INTERPRETED = True
    busy = root / f"{marker}.compiling"
    import subprocess
    import time

    try:
        fd = os.open(busy, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:  # another command started it; a stale mark (over 15 min) is replaced
        try:
            fresh = time.time() - busy.stat().st_mtime < 900
        except OSError:
            fresh = False
        if fresh:
            _say(f"relaxmpc: the {marker.upper()} kernels are compiling in the background; this process runs "
                 "them interpreted (the same algorithm, slower)")
            return True
        busy.unlink(missing_ok=True)
        try:
            fd = os.open(busy, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return True
    os.close(fd)
    env = {**os.environ, "RELAXMPC_JIT": "compile"}
    subprocess.Popen([sys.executable, "-m", "relaxmpc.warmup", "--mark", str(busy)], env=env,
                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    _say(f"relaxmpc: compiling the {marker.upper()} kernels in the background (once per machine, about 1-2 "
         f"minutes of CPU; cached in {root}); this process runs them interpreted (the same algorithm, slower)")
    _ANNOUNCED.add(marker)
    return True


def _say(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def njit(*args, **kwargs):
    """``numba.njit(cache=True, error_model="numpy", ...)``; the identity without Numba or when
    this process runs the kernels interpreted (:func:`prefer_background_compile`)."""
    if _njit is None or _INTERPRETED:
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
    if marker in _MARKED or interpreted():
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
    if marker in _ANNOUNCED:
        return
    _ANNOUNCED.add(marker)  # checked once per process (a file test per solve cost ~20 us)
    if compiled(marker) or interpreted():
        return
    where = cache_root()
    print(f"relaxmpc: compiling {what} for this machine (once, about {seconds}; cached in "
          f"{where if where else 'no folder: every process'})", file=sys.stderr, flush=True)


if _MODE == "background":
    prefer_background_compile()
