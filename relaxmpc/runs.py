"""Closed-loop runs of the reproduction on a local process pool, with a data-only cache so that
an interrupted ``relaxmpc reproduce`` resumes.

A run's cache entry is ``<cache>/<key>.json`` (metrics and per-sample solver records) and
``<key>.npz`` (the log's arrays, read with ``allow_pickle=False``); the key hashes the run's full
description and the package's source code, and an entry is validated on load (format, key,
shapes), so a stale or planted file is recomputed, never executed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .io import atomic_write_bytes, atomic_write_text, dumps
from .sim import Scenario, simulate
from .sim.loop import SimulationLog

CACHE_FORMAT = "relaxmpc-run-cache/1"
LOG_ARRAYS = ("times", "positions", "inputs", "commands", "headings", "error", "plans", "effort")


@dataclass(frozen=True)
class Run:
    """One closed-loop run; ``keep_log`` returns the whole log, else metrics only; ``method``,
    ``backend``, ``solver_options`` and ``solve_fn`` (a module-level function, so that the run
    can go to a worker process) go to :func:`relaxmpc.simulate`."""

    scenario: Scenario
    strategy: str
    backend: str | None = None
    keep_log: bool = False
    tags: dict = field(default_factory=dict)
    method: str | None = None
    solver_options: tuple = ()
    solve_fn: object = None


_WARM: set = set()


def warm_up(run: Run) -> None:
    """Run two samples of ``run`` once per process and kind of run, untimed, so that compiling or
    loading the kernels it uses is never charged to the solve times of a table."""
    kind = (run.strategy, run.method, run.backend, type(run.scenario.model).__name__, run.scenario.n_robots)
    if kind in _WARM or run.solve_fn is not None:  # a user's solve function may keep state: not rerun
        return
    _WARM.add(kind)
    short = run.scenario.with_(duration=2 * run.scenario.sample_time)
    simulate(short, run.strategy, method=run.method, backend=run.backend,
             solver_options=dict(run.solver_options), solve_fn=run.solve_fn)


def execute(run: Run):
    """``(metrics, log or None)`` of one run (after :func:`warm_up`)."""
    warm_up(run)
    log = simulate(run.scenario, run.strategy, method=run.method, backend=run.backend,
                   solver_options=dict(run.solver_options), solve_fn=run.solve_fn)
    return log.metrics(), (log if run.keep_log else None)


def describe(value):
    """A JSON-able, deterministic description of a run (dataclasses by type and fields, arrays
    by values), for the cache key."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"__type__": type(value).__qualname__,
                **{f.name: describe(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist()}
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, (list, tuple)):
        return [describe(v) for v in value]
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (int, str, bool)) or value is None:
        return value
    if callable(value) and hasattr(value, "__qualname__"):
        return {"__callable__": f"{getattr(value, '__module__', '')}.{value.__qualname__}"}
    return {"__type__": type(value).__qualname__, **{k: describe(v) for k, v in sorted(vars(value).items())}} \
        if hasattr(value, "__dict__") else repr(value)


@lru_cache(maxsize=1)
@lru_cache(maxsize=1)
def code_version() -> str:
    """A hash of the package's source files: any code change invalidates cached runs."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(path.relative_to(root).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def run_key(run: Run) -> str:
    """The cache name of a run: a hash of its description and of the code version."""
    text = json.dumps({"code": code_version(), "run": describe(run)}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


_SECRET: bytes | None = None


def _secret() -> bytes:
    """This user's key for signing cached runs: 32 random bytes in a file only the user can read
    (``$XDG_CACHE_HOME/relaxmpc/run-cache.key``, created once), or a key for this process alone
    when no such file can be kept (then a cache does not outlive its process)."""
    global _SECRET
    if _SECRET is not None:
        return _SECRET
    import secrets

    try:
        xdg = os.environ.get("XDG_CACHE_HOME")
        folder = (Path(xdg) if xdg else Path.home() / ".cache") / "relaxmpc"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / "run-cache.key"
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0), 0o600)
        except FileExistsError:
            data = path.read_bytes()
            if len(data) != 32:
                raise OSError("malformed key") from None
            _SECRET = data
        else:
            data = secrets.token_bytes(32)
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            _SECRET = data
    except (OSError, RuntimeError, KeyError):
        _SECRET = secrets.token_bytes(32)
    return _SECRET


def _signature(meta: dict, arrays: bytes | None) -> str:
    import hmac

    body = dumps({k: v for k, v in meta.items() if k != "mac"}, sort_keys=True).encode()
    digest = hmac.new(_secret(), body, hashlib.sha256)
    if arrays is not None:
        digest.update(hashlib.sha256(arrays).digest())
    return digest.hexdigest()


def store_signed(path: Path, data: dict) -> None:
    """Write a JSON record signed with this user's key (atomically)."""
    record = json.loads(dumps(data))
    record["mac"] = _signature(record, None)
    atomic_write_text(path, dumps(record))


def load_signed(path: Path) -> dict | None:
    """A record written by :func:`store_signed` of this user, or None (absent, edited, planted)."""
    import hmac

    from .errors import InvalidInputError
    from .io import parse_json, read_text

    try:
        record = parse_json(read_text(path), str(path))
    except (InvalidInputError, OSError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("mac"), str):
        return None
    if not hmac.compare_digest(record["mac"], _signature(record, None)):
        return None
    return {k: v for k, v in record.items() if k != "mac"}


def _store(path: Path, key: str, run: Run, out) -> None:
    """Write a finished run: its complete description and the code version (checked field by
    field when read back), its metrics and log, signed with this user's key (HMAC-SHA256), so
    that an edited, stale or planted entry is recomputed, never used."""
    metrics, log = out
    meta = {"format": CACHE_FORMAT, "key": key, "code": code_version(), "run": describe(run),
            "metrics": metrics, "has_log": log is not None}
    arrays = None
    if log is not None:
        import io

        buffer = io.BytesIO()
        np.savez(buffer, **{name: np.asarray(getattr(log, name), dtype=float) for name in LOG_ARRAYS})
        arrays = buffer.getvalue()
        atomic_write_bytes(path.with_suffix(".npz"), arrays)
        meta["solver"] = log.solver
        meta["strategy"] = log.strategy
        meta["failures"] = [log.failures, log.first_failure]
    meta = json.loads(dumps(meta))  # as it reads back
    meta["mac"] = _signature(meta, arrays)
    atomic_write_text(path.with_suffix(".json"), dumps(meta))


def _inf(value):
    return math.inf if value is None else value


def _restore(path: Path, key: str, run: Run):
    """The cached ``(metrics, log)`` of a run, or None when absent or invalid (never executes
    anything from the file)."""
    from .errors import InvalidInputError
    from .io import parse_json, read_text

    meta_path = path.with_suffix(".json")
    if not meta_path.exists():
        return None
    try:
        meta = parse_json(read_text(meta_path), str(meta_path))
    except InvalidInputError:
        return None
    if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT or meta.get("key") != key:
        return None
    if meta.get("code") != code_version() or meta.get("run") != json.loads(dumps(describe(run))):
        return None  # another configuration's entry under this name, or another code version
    arrays_bytes = None
    if meta.get("has_log"):
        try:
            arrays_bytes = path.with_suffix(".npz").read_bytes()
        except OSError:
            return None
    import hmac

    if not isinstance(meta.get("mac"), str) or not hmac.compare_digest(meta["mac"], _signature(meta, arrays_bytes)):
        return None  # edited, or not written by this user's relaxmpc
    metrics = meta.get("metrics")
    if not isinstance(metrics, dict):
        return None
    for name in ("conv_time_s", "energy", "final_error_m"):
        if name in metrics:
            metrics[name] = _inf(metrics[name])
    if not meta.get("has_log"):
        return (metrics, None) if not run.keep_log else None
    import io

    try:
        with np.load(io.BytesIO(arrays_bytes), allow_pickle=False) as data:
            arrays = {name: np.array(data[name]) for name in LOG_ARRAYS}
    except (OSError, ValueError, KeyError):
        return None
    sc = run.scenario
    K, N = sc.steps, sc.n_robots
    if arrays["positions"].shape != (K + 1, N, 2) or arrays["inputs"].shape != (K, N, 2) or \
            not isinstance(meta.get("solver"), list) or len(meta["solver"]) != K:
        return None
    records = [{k: (math.nan if k == "objective" and v is None else v) for k, v in r.items()}
               for r in meta["solver"]]
    failures = meta.get("failures", [0, ""])
    log = SimulationLog(sc, meta.get("strategy", run.strategy), arrays["times"], arrays["positions"],
                        arrays["inputs"], arrays["commands"], arrays["headings"], arrays["error"], records,
                        arrays["plans"], arrays["effort"], None, [], int(failures[0]), str(failures[1]))
    return metrics, log


def run_all(runs: list[Run], workers: int | None = None, progress: bool = True, desc: str = "runs",
            cache: Path | None = None):
    """Execute runs on a local process pool (results in input order, independent of workers).

    With ``cache``, each finished run is stored there (atomically, data only) and found again by a
    rerun, so an interrupted command resumes where it stopped.
    """
    from .pool import run_parallel

    results: list = [None] * len(runs)
    keys = [run_key(r) for r in runs] if cache is not None else [None] * len(runs)
    todo = []
    for i, key in enumerate(keys):
        restored = None if key is None else _restore(Path(cache) / key, key, runs[i])
        if restored is not None:
            results[i] = restored
        else:
            todo.append(i)
    workers = workers or min(max(len(todo), 1), os.cpu_count() or 1)
    bar = None
    started = time.perf_counter()
    if progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc=desc, unit="run")

    def keep(j, out):
        i = todo[j]
        results[i] = out
        if keys[i] is not None:
            Path(cache).mkdir(parents=True, exist_ok=True)
            _store(Path(cache) / keys[i], keys[i], runs[i], out)
        if bar:
            bar.update()

    try:
        run_parallel(execute, [runs[i] for i in todo], workers, keep)
    finally:
        if bar:
            bar.close()
    if progress and bar is None:  # not a terminal (a log, CI): one line per study
        print(f"{desc}: {len(runs)} runs ({len(runs) - len(todo)} from the cache) in "
              f"{time.perf_counter() - started:.1f} s", file=sys.stderr, flush=True)
    return results
