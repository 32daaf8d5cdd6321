"""Monte Carlo sweeps of closed loops defined in TOML, on a local process pool or a Dask cluster.

A sweep is a grid of factors (fleet size, v_lim, strategy, method, backend, ...) times a number of
seeded random initial placements, over a base scenario (the ``[scenario]`` table, in the schema of
:mod:`relaxmpc.sim.scenario`; default the paper's). Every case is a pure function of its factors
and seed, so the results table is the same whatever runs it. ``results.csv`` is rewritten
atomically as cases finish, under a lock file; a rerun skips the cases already there (rows that
do not validate are computed again), and a folder that holds another configuration's results is
refused.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import numbers
import os
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..checks import number
from ..errors import InvalidInputError, ResourceLimitError
from ..io import atomic_write_text, dumps, output_folder, parse_json, parse_toml, read_text
from ..limits import LIMITS
from ..modelling.formation import Formation, Graph
from ..results import ResultsTable, lock_folder, numeric, read_table

GRID_FACTORS = {"n_robots": "int", "v_lim": "float", "a_lim": "float", "strategy": "str", "method": "str",
                "backend": "str", "graph": "str"}
RESULT_COLUMNS = ["case", "n_robots", "v_lim", "strategy", "method", "backend", "graph", "a_lim", "repetition",
                  "seed", "converged", "conv_time_s", "energy", "final_error_m", "max_leader_distance_m",
                  "mean_solve_ms", "p95_solve_ms", "mean_iterations", "optimal_fraction", "fallbacks", "wall_s"]
FACTOR_COLUMNS = ("n_robots", "v_lim", "strategy", "method", "backend", "graph", "a_lim", "repetition", "seed")
DEFAULTS = {"strategy": "distance", "method": "", "backend": "", "graph": "complete", "a_lim": 15.0, "v_lim": 5.0,
            "n_robots": 3}
TOP_KEYS = {"name", "seed", "repetitions", "duration", "grid", "random", "scenario"}


@dataclass(frozen=True)
class SweepConfig:
    """A parsed sweep: grid factors, repetitions, seed, scenario settings and plug-ins."""

    name: str
    grid: dict
    repetitions: int
    seed: int
    duration: float
    initial_offset: float
    scenario: dict = field(default_factory=dict)
    plugins: tuple = ()

    @property
    def n_cases(self) -> int:
        """The number of cases: repetitions times the product of the grid's sizes."""
        return self.repetitions * math.prod(len(v) for v in self.grid.values())

    def cases(self) -> list[dict]:
        """Every case (a dict of factors, seed and scenario data); the count was checked at load."""
        keys = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            factors = {**DEFAULTS, **dict(zip(keys, values))}
            for rep in range(self.repetitions):
                # the placement depends on (seed, N, repetition) only: strategies and limits are
                # compared on the same starts (paired samples)
                seed = int(hashlib.sha256(f"{self.seed}:{factors['n_robots']}:{rep}".encode()).hexdigest()[:8], 16)
                case = {**factors, "repetition": rep, "seed": seed, "duration": self.duration,
                        "initial_offset": self.initial_offset}
                if self.scenario:
                    case["scenario"] = self.scenario
                if self.plugins:
                    case["plugins"] = list(self.plugins)
                case["case"] = case_id(case)
                out.append(case)
        return out

    def describe(self) -> dict:
        """The configuration as data (stored with the results; a resumed sweep must match it)."""
        return {"name": self.name, "grid": self.grid, "repetitions": self.repetitions, "seed": self.seed,
                "duration": self.duration, "initial_offset": self.initial_offset, "scenario": self.scenario,
                "plugins": list(self.plugins)}


def case_id(case: dict) -> str:
    """A stable identifier of a case: a hash of its factors and seed."""
    key = json.dumps({k: case[k] for k in sorted(case) if k != "case"}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def _value(key: str, kind: str, value):
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise InvalidInputError(key, f"values must be integers, got {value!r}"[:100])
        return int(value)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise InvalidInputError(key, f"values must be numbers, got {value!r}"[:100])
        return float(value)
    if not isinstance(value, str):
        raise InvalidInputError(key, f"values must be strings, got {value!r}"[:100])
    return value


def _number(data: dict, key: str, default, kind: str = "float", low: float = 0.0, strict: bool = True):
    value = data.get(key, default)
    value = _value(key, kind, value)
    if not math.isfinite(value) or (value <= low if strict else value < low):
        raise InvalidInputError(key, f"must be {'>' if strict else '>='} {low:g} and finite, got {value!r}")
    return value


def config_from_dict(data: dict, name: str = "sweep", plugins: list[str] | tuple = ()) -> SweepConfig:
    """Validate a sweep configuration (errors name the key); methods, backends, strategies and
    the base scenario are checked here, before any work.

    A configuration is data: it runs no code. ``plugins`` are the modules the caller asked for
    (``--plugin`` on the command line), imported here and again in every worker."""
    from ..plugins import load_plugins

    if not isinstance(data, dict):
        raise InvalidInputError("config", "must be a table")
    if "plugins" in data:
        raise InvalidInputError("plugins", "a sweep config runs no code; load plug-ins with --plugin MODULE on "
                                           "the command line")
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise InvalidInputError(sorted(unknown)[0], f"unknown key; known: {', '.join(sorted(TOP_KEYS))}")
    plugins = list(plugins)
    if not all(isinstance(p, str) for p in plugins):
        raise InvalidInputError("plugins", "must be module names")
    load_plugins(plugins, entry_points=False)
    grid = data.get("grid")
    if not isinstance(grid, dict) or not grid:
        raise InvalidInputError("grid", "a [grid] table with at least one factor is required")
    parsed = {}
    for key, values in grid.items():
        if key not in GRID_FACTORS:
            raise InvalidInputError(f"grid.{key}", f"unknown factor; known: {', '.join(GRID_FACTORS)}")
        if not isinstance(values, list) or not values:
            raise InvalidInputError(f"grid.{key}", "must be a non-empty list")
        parsed[key] = [_value(f"grid.{key}", GRID_FACTORS[key], v) for v in values]
    for n in parsed.get("n_robots", []):
        if n < 3:
            raise InvalidInputError("grid.n_robots", f"fleet sizes must be at least 3, got {n}")
        if n > LIMITS.max_robots:
            raise ResourceLimitError("grid.n_robots", f"{n} robots exceed the limit of {LIMITS.max_robots}")
    for key in ("v_lim", "a_lim"):
        for v in parsed.get(key, []):
            if not math.isfinite(v) or v <= 0:
                raise InvalidInputError(f"grid.{key}", f"limits must be positive and finite, got {v}")
    _check_names(parsed)
    reps = data.get("repetitions", 1)
    if isinstance(reps, bool) or not isinstance(reps, int) or reps < 1:
        raise InvalidInputError("repetitions", f"must be a positive integer, got {reps!r}"[:100])
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InvalidInputError("seed", f"must be a non-negative integer, got {seed!r}"[:100])
    duration = _number(data, "duration", 10.0)
    random = data.get("random", {})
    if not isinstance(random, dict):
        raise InvalidInputError("random", "must be a table")
    if set(random) - {"initial_offset"}:
        raise InvalidInputError(f"random.{sorted(set(random) - {'initial_offset'})[0]}",
                                "unknown key; known: initial_offset")
    offset = _number({"random.initial_offset": random.get("initial_offset", 1.0)}, "random.initial_offset", 1.0,
                     strict=False)
    scenario = data.get("scenario", {})
    if not isinstance(scenario, dict):
        raise InvalidInputError("scenario", "must be a table")
    if "name" in data and not isinstance(data["name"], str):
        raise InvalidInputError("name", f"must be a string, got a {type(data['name']).__name__}")
    config = SweepConfig(str(data.get("name", name))[:80], parsed, reps, seed, duration, offset, scenario,
                         tuple(plugins))
    if config.n_cases > LIMITS.max_sweep_cases:
        raise ResourceLimitError("repetitions", f"the sweep has {config.n_cases} cases, more than the limit of "
                                                f"{LIMITS.max_sweep_cases} (max_sweep_cases)")
    # the base scenario and the duration, checked by building the first case's scenario
    first = {**DEFAULTS, **{k: v[0] for k, v in parsed.items()}, "repetition": 0, "seed": 0,
             "duration": duration, "initial_offset": offset, "scenario": scenario}
    base = scenario_for(first)
    from ..sim.loop import check_solver_choice

    # the solver section of [scenario] with every method and backend of the grid: a typo is an
    # error here, before any case runs
    for m in [m for m in parsed.get("method", []) if m] or [base.method]:
        for b in [b for b in parsed.get("backend", []) if b] or [base.backend]:
            check_solver_choice(m, b, base.solver_options, where="scenario.")
    return config


def _check_names(parsed: dict) -> None:
    from ..qp import ROUTES
    from ..sim import STRATEGIES
    from ..solvers import METHODS

    for s in parsed.get("strategy", []):
        STRATEGIES.lookup(s, "grid.strategy")
    for m in parsed.get("method", []):
        if m:
            METHODS.lookup(m, "grid.method")
    for b in parsed.get("backend", []):
        if b:
            ROUTES.lookup(b, "grid.backend")
    for g in parsed.get("graph", []):
        if g not in ("complete", "minimally-rigid"):
            raise InvalidInputError("grid.graph", f"must be complete or minimally-rigid, got {g!r}")


def load_config(path: str | Path, plugins: list[str] | tuple = ()) -> SweepConfig:
    """Read and validate a sweep TOML file (errors name the key); ``plugins`` as in
    :func:`config_from_dict` (the file itself runs no code)."""
    text = read_text(path, "config")
    return config_from_dict(parse_toml(text, repr(str(path))), Path(path).stem, plugins)


def scenario_for(case: dict):
    """The closed-loop scenario of one case: the base scenario (SPEC §4 by default) with N robots,
    the case's limits and a random start."""
    from ..sim import paper_scenario
    from ..sim.scenario import scenario_from_dict

    n = case["n_robots"]
    edges = None if case["graph"] == "complete" else Graph.minimally_rigid(n).edges
    formation = Formation.isosceles() if n == 3 and edges is None else Formation.regular_polygon(n, 1.5, edges)
    line = np.array([[0.0, 1.0]] + [[1.5 * ((k + 2) // 2) * (-1) ** (k + 1), 1.0] for k in range(n - 1)])
    rng = np.random.default_rng(case["seed"])
    start = line + rng.uniform(-case["initial_offset"], case["initial_offset"], size=line.shape)
    start[0] = [0.0, 1.0]
    base = case.get("scenario")
    changes = dict(v_lim=case["v_lim"], a_lim=case["a_lim"], formation=formation, initial_positions=start,
                   duration=case["duration"], strategy=case["strategy"])
    if base:
        data = dict(base)
        data.pop("formation", None)
        data.pop("initial", None)
        data["initial"] = {"positions": start.tolist()}
        data["formation"] = {"kind": "positions", "positions": formation.positions.tolist()}
        sc = scenario_from_dict(data, "scenario.")
        changes.pop("initial_positions")
        return sc.with_(**changes)
    return paper_scenario(**changes)


def run_case(case: dict) -> dict:
    """Simulate one case; returns its results row (a pure function of the case)."""
    import warnings

    from ..plugins import load_plugins
    from ..runs import code_version
    from ..sim import simulate

    load_plugins(case.get("plugins", []), entry_points=False)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = simulate(scenario_for(case), case["strategy"], method=case["method"] or None,
                       backend=case["backend"] or None)
    m = log.metrics()
    row = {k: case[k] for k in ("case",) + FACTOR_COLUMNS}
    row.update(converged=m["converged"], conv_time_s=m["conv_time_s"], energy=m["energy"],
               final_error_m=m["final_error_m"], max_leader_distance_m=m["max_leader_distance_m"],
               mean_solve_ms=1e3 * m["mean_solve_time_s"], p95_solve_ms=1e3 * m["p95_solve_time_s"],
               mean_iterations=m["mean_iterations"], optimal_fraction=m["optimal_fraction"],
               fallbacks=m["fallbacks"], wall_s=time.perf_counter() - start)
    row["_code"] = code_version()
    return row


def read_results(out: Path) -> list[dict]:
    """The rows of ``out/results.csv``."""
    return read_table(Path(out) / "results.csv")


def _matches(row: dict, case: dict, code: str) -> bool:
    """A returned row belongs to its case (guards against results planted by another client of a
    shared scheduler)."""
    if not isinstance(row, dict) or row.get("case") != case["case"] or row.get("_code") != code:
        return False
    for key in FACTOR_COLUMNS:
        if str(row.get(key)) != str(case[key]):
            return False
    return all(c in row for c in RESULT_COLUMNS)


TIMING_COLUMNS = ("mean_solve_ms", "p95_solve_ms", "wall_s")  # measured, not computed: never compared
VERIFY_FRACTION = 0.05
WORKER_TIMEOUT = 60.0


def _disagreement(row: dict, local: dict) -> str:
    """The first result column in which a cluster's row differs from the local recomputation of
    its case ("" when they agree; numbers to 1e-6 relative, timings left out)."""
    for column in RESULT_COLUMNS:
        if column in TIMING_COLUMNS:
            continue
        a, b = row.get(column), local.get(column)
        try:
            x, y = float(a), float(b)
        except (TypeError, ValueError):
            if str(a) != str(b):
                return f"{column} ({a!r} against {b!r} here)"
            continue
        if not (math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-9) or (math.isnan(x) and math.isnan(y))):
            return f"{column} ({a!r} against {b!r} here)"
    return ""


def _check_folder(out: Path, config: SweepConfig) -> None:
    """A folder is new (nothing of a sweep in it), or holds this very configuration: a folder with
    results but no valid ``config.json`` is refused, never overwritten."""
    path = out / "config.json"
    if not path.exists():
        if (out / "results.csv").exists():
            raise InvalidInputError("--out", f"{str(out)!r} holds sweep results without their config.json; "
                                             "use a new folder (nothing was changed)")
        return
    try:
        previous = parse_json(read_text(path), str(path))
    except InvalidInputError as exc:
        raise InvalidInputError("--out", f"{str(out)!r}: its config.json is not valid ({exc.problem[:80]}); use a "
                                         "new folder (nothing was changed)") from None
    if not isinstance(previous, dict):
        raise InvalidInputError("--out", f"{str(out)!r}: its config.json is not a sweep configuration")
    if previous != json.loads(dumps(config.describe())):
        raise InvalidInputError("--out", f"{str(out)!r} holds the results of another configuration "
                                         f"({previous.get('name', '?')!r}); use a new folder")


def connect(scheduler: str, security=None, timeout: float = 5.0):
    """A Dask client for ``scheduler`` (``tcp://host:port`` or ``tls://host:port``), or a clear error
    within ``timeout`` seconds."""
    from urllib.parse import urlparse

    parsed = urlparse(scheduler)
    if parsed.scheme not in ("tcp", "tls") or not parsed.hostname or not parsed.port:
        raise InvalidInputError("--scheduler", f"must look like tcp://host:port or tls://host:port, got {scheduler!r}")
    try:
        from dask.distributed import Client
    except ImportError:
        raise InvalidInputError("--scheduler", "Dask is not installed: pip install 'relaxmpc[dask]'") from None
    try:
        return Client(scheduler, timeout=timeout, security=security)
    except (OSError, TimeoutError) as exc:
        raise InvalidInputError("--scheduler", f"cannot reach {scheduler!r}: {' '.join(str(exc).split())[:120]}") \
            from None


def run_sweep(config: SweepConfig, out: Path, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, client=None, security=None, worker_timeout: float = WORKER_TIMEOUT,
              verify_fraction: float = VERIFY_FRACTION) -> list[dict]:
    """Run every case not yet in ``out/results.csv``; local pool by default, Dask with
    ``scheduler`` (an address such as ``tcp://host:8786``) or an existing ``client``.

    On Dask, the sweep waits at most ``worker_timeout`` seconds for a worker to join, and
    recomputes here the first row the cluster returns and a random ``verify_fraction`` of the
    others (drawn from the operating system's randomness, so a worker cannot know which): a row
    that differs from its recomputation stops the sweep before it is written, naming the case.
    """
    if not 0.0 <= number("--verify-fraction", verify_fraction) <= 1.0:
        raise InvalidInputError("--verify-fraction", f"must be a number in [0, 1], got {verify_fraction!r}")
    if not number("--worker-timeout", worker_timeout) > 0:
        raise InvalidInputError("--worker-timeout", f"must be a positive number of seconds, got {worker_timeout!r}")
    out = output_folder(out)
    own = client is None and scheduler is not None
    if own:
        client = connect(scheduler, security)  # fail fast, before anything is written
    try:
        if client is not None:
            _wait_for_a_worker(client, worker_timeout)  # before the folder is touched
        return _run_locked(config, out, workers, progress, client, verify_fraction)
    finally:
        if own:
            client.close()


def _wait_for_a_worker(client, timeout: float) -> None:
    try:
        client.wait_for_workers(1, timeout=timeout)
    except (TimeoutError, OSError):
        address = getattr(getattr(client, "scheduler", None), "address", "the scheduler")
        raise InvalidInputError("--scheduler", f"no Dask worker joined {address} within {timeout:g} s (start one "
                                               "with `dask worker ADDRESS`, or wait longer with --worker-timeout); "
                                               "nothing was changed") from None


def _run_locked(config: SweepConfig, out: Path, workers, progress: bool, client,
                verify_fraction: float = VERIFY_FRACTION) -> list[dict]:
    from ..pool import run_parallel
    from ..runs import code_version

    with lock_folder(out, "sweep results"):
        _check_folder(out, config)
        atomic_write_text(out / "config.json", dumps(config.describe(), indent=1))
        cases = config.cases()
        order = {c["case"]: i for i, c in enumerate(cases)}
        table = ResultsTable(out / "results.csv", RESULT_COLUMNS, ("case",),
                             numeric("n_robots", "v_lim", "conv_time_s", "energy", "final_error_m", "wall_s"),
                             digits=10).load()
        table.keep_only({(c,) for c in order})
        todo = [c for c in cases if not table.has(c["case"])]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(cases), initial=len(cases) - len(todo), desc=config.name, unit="case")

        def collect(row):
            row = {k: v for k, v in row.items() if not k.startswith("_")}
            table.add(row, write=False)
            table.write(order=lambda r: order.get(r["case"], len(order)))
            if bar:
                bar.update()

        code = code_version()
        try:
            if todo and client is not None:
                from dask.distributed import as_completed

                token = secrets.token_hex(8)  # keys unique per run: no other client's results are picked up
                futures = client.map(run_case, todo, pure=False,
                                     key=[f"relaxmpc-case-{c['case']}-{token}" for c in todo])
                index = {f.key: c for f, c in zip(futures, todo)}
                draw = secrets.SystemRandom()
                checked = 0
                for future in as_completed(futures):
                    case = index[future.key]
                    row = future.result()
                    if not _matches(row, case, code):
                        raise InvalidInputError("--scheduler", f"the result of case {case['case']} does not "
                                                               "match its case (a foreign or stale result)")
                    if checked == 0 or draw.random() < verify_fraction:
                        checked += 1
                        differs = _disagreement(row, run_case(case))
                        if differs:
                            for other in futures:
                                other.cancel()
                            raise InvalidInputError("--scheduler", f"the cluster's result of case {case['case']} "
                                                                   f"differs from its recomputation here in "
                                                                   f"{differs}: a worker does not run this code "
                                                                   "faithfully; that row was not written")
                    collect(row)
            elif todo:
                run_parallel(run_case, todo, workers or os.cpu_count() or 1, lambda i, row: collect(row))
        finally:
            if bar:
                bar.close()
            table.write(order=lambda r: order.get(r["case"], len(order)))
        return read_results(out)
