"""Seeded, deterministic sets of distance-MPC instances for solver comparisons.

Two sources: states sampled along closed-loop runs (paper scenario and the five-robot variant, at
v_lim 5 and 2.3, driven by either strategy, from the SPEC start and random starts), each with the
warm start the closed loop would use; and cold random problems without an initial guess.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..instances import save_instance
from ..io import output_folder
from ..modelling.formation import Formation
from ..modelling.problems import DistanceMPC
from ..results import read_table, write_table
from ..sim import paper_scenario, simulate
from ..sim.loop import mpc_problem

MANIFEST_COLUMNS = ["id", "file", "source", "n_robots", "scenario", "v_lim", "strategy", "sample", "seed"]


def _scenarios(seed: int, random_starts: int):
    from ..paper.scenarios import five_robot_scenario

    rng = np.random.default_rng(seed)
    for n_robots, base in ((3, paper_scenario()), (5, five_robot_scenario())):
        yield n_robots, "spec-start", 0, base
        for k in range(random_starts):
            p = base.initial_positions.copy()
            p[1:] += rng.uniform(-1.0, 1.0, size=p[1:].shape)
            yield n_robots, "random-start", k + 1, base.with_(initial_positions=p)


def closed_loop_instances(seed: int = 0, every: int = 25, random_starts: int = 2):
    """Yield (metadata, DistanceMPC) for states sampled every ``every`` steps along closed loops."""
    for n_robots, label, start, base in _scenarios(seed, random_starts):
        for v_lim in (5.0, 2.3):
            for strategy in ("distance", "centroid"):
                sc = base.with_(v_lim=v_lim)
                log = simulate(sc, strategy)
                for k in range(0, len(log.inputs), every):
                    previous = log.inputs[k - 1] if k > 0 else np.zeros_like(log.inputs[0])
                    plan = None
                    if k > 0:
                        plan = np.concatenate([log.plans[k - 1][1:], log.plans[k - 1][-1:]])
                    problem, _ = mpc_problem(sc, "distance", k * sc.sample_time, log.positions[k], previous, plan)
                    yield ({"source": "closed-loop", "n_robots": n_robots, "scenario": label, "v_lim": v_lim,
                            "strategy": strategy, "sample": k, "seed": start}, problem)


def cold_instances(seed: int = 0, count: int = 24):
    """Yield (metadata, DistanceMPC) for random problems: positions, previous and leader inputs."""
    rng = np.random.default_rng(seed + 1)
    for n_robots in (3, 5):
        formation = Formation.isosceles() if n_robots == 3 else Formation.regular_polygon(5, 1.5)
        for k in range(count):
            v_lim = float(rng.choice([2.3, 5.0]))
            positions = rng.normal(scale=1.5, size=(n_robots, 2))
            positions[0] = 0.0
            previous = rng.uniform(-0.8, 0.8, size=(n_robots, 2)) * min(v_lim, 2.0)
            heading = rng.uniform(-0.6, 0.6)
            leader = 2.0 * np.array([np.cos(heading), np.sin(heading)]) + rng.normal(scale=0.3, size=(20, 2))
            problem = DistanceMPC.from_formation(formation, positions=positions, previous_inputs=previous,
                                                 leader_inputs=leader, v_lim=v_lim)
            yield ({"source": "cold", "n_robots": n_robots, "scenario": "random", "v_lim": v_lim,
                    "strategy": "", "sample": "", "seed": k}, problem)


def generate(out: Path, seed: int = 0, every: int = 25, random_starts: int = 2, cold: int = 24,
             progress: bool = True, family: str = "steady", sizes=None) -> list[dict]:
    """Write instance files and ``manifest.csv`` into ``out``; returns the manifest rows.

    ``family="steady"``: states of the paper's closed loops and cold random problems;
    ``family="transient"``: the hard transient states of large fleets
    (:func:`relaxmpc.studies.transient.transient_instances`, fleet sizes ``sizes``)."""
    out = output_folder(out)
    if family == "transient":
        from .transient import SIZES, transient_instances

        items = list(transient_instances(sizes or SIZES, seed=seed))
    elif family == "steady":
        items = [*closed_loop_instances(seed, every, random_starts), *cold_instances(seed, cold)]
    else:
        raise InvalidInputError("--family", f"must be steady or transient, got {family!r}")
    rows = []
    iterator = items
    if progress:
        from tqdm import tqdm

        iterator = tqdm(items, desc="instances", unit="file")
    for index, (meta, problem) in enumerate(iterator):
        name = f"i{index:04d}"
        save_instance(problem, out / f"{name}.json")
        rows.append({"id": name, "file": f"{name}.json", **meta})
    write_table(out / "manifest.csv", rows, MANIFEST_COLUMNS)
    return rows


def read_manifest(directory: Path) -> list[dict]:
    """The manifest rows of an instance directory (or every ``*.json`` file if there is none)."""
    directory = Path(directory)
    path = directory / "manifest.csv"
    if path.exists():
        rows = read_table(path)
        seen: dict = {}
        for index, row in enumerate(rows):
            key = row.get("id")
            if key in seen:
                raise InvalidInputError("manifest.csv", f"duplicate id {key!r} (rows {seen[key] + 1} and {index + 1})")
            seen[key] = index
        return rows
    return [{"id": p.stem, "file": p.name, "source": "", "n_robots": ""} for p in sorted(directory.glob("*.json"))]
