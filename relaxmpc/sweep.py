"""Monte Carlo sweeps of closed loops defined in TOML, on a local process pool or a Dask cluster.

A sweep is a grid of factors (fleet size, v_lim, strategy, solver backend, ...) times a number of
seeded random initial placements. Every case is a pure function of its factors and seed, so the
results table is the same whatever runs it; ``results.csv`` is rewritten atomically as cases
finish, and a rerun skips the cases already there.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InvalidInputError
from .formation import Formation, Graph
from .instances import atomic_write_text
from .sim import paper_scenario, simulate

try:
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

GRID_FACTORS = {"n_robots": int, "v_lim": float, "strategy": str, "backend": str, "graph": str, "a_lim": float}
RESULT_COLUMNS = ["case", "n_robots", "v_lim", "strategy", "backend", "graph", "a_lim", "repetition", "seed",
                  "converged", "conv_time_s", "energy", "final_error_m", "max_leader_distance_m",
                  "mean_solve_ms", "p95_solve_ms", "mean_iterations", "optimal_fraction", "fallbacks", "wall_s"]
DEFAULTS = {"strategy": "distance", "backend": "", "graph": "complete", "a_lim": 15.0, "v_lim": 5.0, "n_robots": 3}


@dataclass(frozen=True)
class SweepConfig:
    """A parsed sweep: grid factors, repetitions, seed and scenario settings."""

    name: str
    grid: dict
    repetitions: int
    seed: int
    duration: float
    initial_offset: float

    def cases(self) -> list[dict]:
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
                case["case"] = case_id(case)
                out.append(case)
        return out


def case_id(case: dict) -> str:
    key = json.dumps({k: case[k] for k in sorted(case) if k != "case"}, sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def load_config(path: str | Path) -> SweepConfig:
    """Read and validate a sweep TOML file (errors name the key)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InvalidInputError("config", f"cannot read {str(path)!r}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InvalidInputError("config", f"{str(path)!r} is not valid TOML: {exc}") from None
    grid = data.get("grid")
    if not isinstance(grid, dict) or not grid:
        raise InvalidInputError("grid", "a [grid] table with at least one factor is required")
    parsed = {}
    for key, values in grid.items():
        if key not in GRID_FACTORS:
            raise InvalidInputError(f"grid.{key}", f"unknown factor; known: {', '.join(GRID_FACTORS)}")
        if not isinstance(values, list) or not values:
            raise InvalidInputError(f"grid.{key}", "must be a non-empty list")
        try:
            parsed[key] = [GRID_FACTORS[key](v) for v in values]
        except (TypeError, ValueError):
            raise InvalidInputError(f"grid.{key}", f"values must be {GRID_FACTORS[key].__name__}") from None
    for n in parsed.get("n_robots", []):
        if n < 3:
            raise InvalidInputError("grid.n_robots", f"fleet sizes must be at least 3, got {n}")
    for v in parsed.get("v_lim", []) + parsed.get("a_lim", []):
        if not math.isfinite(v) or v <= 0:
            raise InvalidInputError("grid.v_lim", f"limits must be positive, got {v}")
    for s in parsed.get("strategy", []):
        if s not in ("distance", "centroid"):
            raise InvalidInputError("grid.strategy", f"must be distance or centroid, got {s!r}")
    for g in parsed.get("graph", []):
        if g not in ("complete", "minimally-rigid"):
            raise InvalidInputError("grid.graph", f"must be complete or minimally-rigid, got {g!r}")
    random = data.get("random", {})
    reps = data.get("repetitions", 1)
    if not isinstance(reps, int) or reps < 1:
        raise InvalidInputError("repetitions", f"must be a positive integer, got {reps!r}")
    duration = float(data.get("duration", 10.0))
    if not math.isfinite(duration) or duration <= 0:
        raise InvalidInputError("duration", f"must be positive, got {duration}")
    offset = float(random.get("initial_offset", 1.0))
    if not math.isfinite(offset) or offset < 0:
        raise InvalidInputError("random.initial_offset", f"must be non-negative, got {offset}")
    return SweepConfig(str(data.get("name", path.stem)), parsed, reps, int(data.get("seed", 0)), duration, offset)


def scenario_for(case: dict):
    """The closed-loop scenario of one case: the SPEC §4 scenario with N robots and a random start."""
    n = case["n_robots"]
    edges = None if case["graph"] == "complete" else Graph.minimally_rigid(n).edges
    formation = Formation.isosceles() if n == 3 and edges is None else Formation.regular_polygon(n, 1.5, edges)
    line = np.array([[0.0, 1.0]] + [[1.5 * ((k + 2) // 2) * (-1) ** (k + 1), 1.0] for k in range(n - 1)])
    rng = np.random.default_rng(case["seed"])
    start = line + rng.uniform(-case["initial_offset"], case["initial_offset"], size=line.shape)
    start[0] = [0.0, 1.0]
    return paper_scenario(v_lim=case["v_lim"], a_lim=case["a_lim"], formation=formation, initial_positions=start,
                          duration=case["duration"])


def run_case(case: dict) -> dict:
    """Simulate one case; returns its results row (a pure function of the case)."""
    import warnings

    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = simulate(scenario_for(case), case["strategy"], backend=case["backend"] or None)
    m = log.metrics()
    row = {k: case[k] for k in ("case", "n_robots", "v_lim", "strategy", "backend", "graph", "a_lim",
                                "repetition", "seed")}
    row.update(converged=m["converged"], conv_time_s=m["conv_time_s"], energy=m["energy"],
               final_error_m=m["final_error_m"], max_leader_distance_m=m["max_leader_distance_m"],
               mean_solve_ms=1e3 * m["mean_solve_time_s"], p95_solve_ms=1e3 * m["p95_solve_time_s"],
               mean_iterations=m["mean_iterations"], optimal_fraction=m["optimal_fraction"],
               fallbacks=m["fallbacks"], wall_s=time.perf_counter() - start)
    return row


def _fmt(v) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.10g}"
    return str(v)


def read_results(out: Path) -> list[dict]:
    path = Path(out) / "results.csv"
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _write(out: Path, rows: list[dict], order: dict[str, int]) -> None:
    rows = sorted(rows, key=lambda r: order.get(r["case"], len(order)))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, RESULT_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: _fmt(r[k]) for k in RESULT_COLUMNS})
    atomic_write_text(Path(out) / "results.csv", buffer.getvalue())


def run_sweep(config: SweepConfig, out: Path, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True, client=None) -> list[dict]:
    """Run every case not yet in ``out/results.csv``; local pool by default, Dask with
    ``scheduler`` (an address such as ``tcp://host:8786``) or an existing ``client``."""
    import os

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cases = config.cases()
    order = {c["case"]: i for i, c in enumerate(cases)}
    rows = [r for r in read_results(out) if r["case"] in order]
    done = {r["case"] for r in rows}
    todo = [c for c in cases if c["case"] not in done]
    atomic_write_text(out / "config.json", json.dumps({"name": config.name, "grid": config.grid,
                                                      "repetitions": config.repetitions, "seed": config.seed,
                                                      "duration": config.duration,
                                                      "initial_offset": config.initial_offset}, indent=1))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(cases), initial=len(cases) - len(todo), desc=config.name, unit="case")

    def collect(row):
        rows.append({k: _fmt(v) for k, v in row.items()})
        _write(out, rows, order)
        bar and bar.update()

    if todo and (scheduler or client is not None):
        from dask.distributed import Client, as_completed

        own = client is None
        client = client or Client(scheduler)
        try:
            futures = client.map(run_case, todo, pure=True, key=[f"relaxmpc-case-{c['case']}" for c in todo])
            for future in as_completed(futures):
                collect(future.result())
        finally:
            if own:
                client.close()
    elif todo:
        workers = workers or os.cpu_count() or 1
        if workers == 1:
            for case in todo:
                collect(run_case(case))
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers) as pool:
                for future in as_completed([pool.submit(run_case, c) for c in todo]):
                    collect(future.result())
    if bar:
        bar.close()
    _write(out, rows, order)
    return read_results(out)
