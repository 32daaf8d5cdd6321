"""Solution quality of the single start on held-out transient fleets: does ``scp-local`` reach a J
no worse than IPOPT's from the same start?

The families are built here and nowhere else in the project (no solver setting was tuned on them):
grid formations (spacing 1.0-1.6 m, turned by a random angle) on two kinds of graph,

- ``grid-henneberg``: a random minimally rigid graph (Henneberg type I: each robot joins two
  earlier ones; 2N - 3 edges), where reflections of a robot across its two neighbours' line make
  the local minima;
- ``grid-braced``: the grid's own edges and one diagonal per cell (rigid, redundant);

with positions perturbed off the shape (normal, scale 0.2-0.8 m), random previous inputs (uniform
in ±2.5 m/s), and a leader turning at a random rate (±2 rad/s, speed 0.5-2.5 m/s), at N = 6, 9, 12,
16 and 20, eight states each. Every method starts from the problem's default guess (the previous
inputs held). IPOPT is the ``ipopt`` method (exact Hessian, tolerance 1e-8, the given start
alone); every J is the problem's own, evaluated at each answer.

    python benchmarks/quality/run.py            # quality.csv, quality.md

Besides the headline, the run records (i) each miss's cause: ``scp-local`` restarted from IPOPT's
answer, which stays there when that answer is a local minimum of another basin; and (ii) the
single start's sensitivity to its first trust radius and its model on the same states.
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import numpy as np

import relaxmpc as rm
from relaxmpc.results import write_table

HERE = Path(__file__).resolve().parent
SIZES = (6, 9, 12, 16, 20)
PER_SIZE = 8
FAMILIES = ("grid-henneberg", "grid-braced")
NO_WORSE = 1e-6  # J_a is no worse than J_b when J_a <= J_b (1 + NO_WORSE)
COLUMNS = ["family", "n_robots", "state", "J_local", "J_default", "J_ipopt", "local_no_worse", "default_no_worse",
           "ipopt_no_worse", "local_iterations", "local_status", "ipopt_status", "from_ipopt_J"]


def _grid(n: int, spacing: float) -> np.ndarray:
    cols = int(np.ceil(np.sqrt(n)))
    return spacing * np.array([(i % cols, i // cols) for i in range(n)], dtype=float)


def _henneberg(n: int, rng) -> list:
    edges = [(0, 1)]
    for k in range(2, n):
        a, b = rng.choice(k, 2, replace=False)
        edges += [(int(a), k), (int(b), k)]
    return edges


def _braced(n: int) -> list:
    """The grid's edges (right and down neighbours) and each cell's diagonal, sorted."""
    cols = int(np.ceil(np.sqrt(n)))
    edges = []
    for i in range(n):
        right = i % cols + 1 < cols
        edges += [(i, j) for j, keep in ((i + 1, right), (i + cols, True), (i + cols + 1, right)) if keep and j < n]
    return sorted(edges)


def states(family: str, n: int, count: int, seed: int):
    """``count`` held-out transient states of one family and size."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        shape = _grid(n, rng.uniform(1.0, 1.6))
        edges = _henneberg(n, rng) if family == "grid-henneberg" else _braced(n)
        d = np.array([np.linalg.norm(shape[j] - shape[i]) for i, j in edges])
        turn = rng.uniform(0, 2 * np.pi)
        rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        positions = shape @ rotation.T + rng.normal(scale=rng.uniform(0.2, 0.8), size=shape.shape)
        previous = rng.uniform(-2.5, 2.5, size=shape.shape)
        rate, heading, speed = rng.uniform(-2, 2), rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 2.5)
        t = np.arange(20) * 0.05
        leader = speed * np.column_stack([np.cos(heading + rate * t), np.sin(heading + rate * t)])
        yield rm.DistanceMPC(edges=tuple(edges), desired_distances=d, positions=positions,
                             previous_inputs=previous, leader_inputs=leader)


def no_worse(a: float, b: float) -> bool:
    return bool(a <= b * (1 + NO_WORSE) + 1e-12)


def all_states():
    for family in FAMILIES:
        for n in SIZES:
            seed = 7000 + 100 * FAMILIES.index(family) + n
            for k, problem in enumerate(states(family, n, PER_SIZE, seed)):
                yield family, n, k, problem


def measure(problem) -> dict:
    z0 = problem.default_guess()
    local = rm.solve(problem, method="scp-local", initial_guess=z0)
    default = rm.solve(problem, method="scp", initial_guess=z0)
    ipopt = rm.solve(problem, method="ipopt", initial_guess=z0, tol=1e-8)
    J_ipopt = ipopt.objective if ipopt.status == "optimal" else np.nan
    row = dict(J_local=local.objective, J_default=default.objective, J_ipopt=J_ipopt,
               local_no_worse=no_worse(local.objective, J_ipopt), default_no_worse=no_worse(default.objective, J_ipopt),
               ipopt_no_worse=no_worse(J_ipopt, local.objective), local_iterations=local.iterations,
               local_status=local.status, ipopt_status=ipopt.status, from_ipopt_J=np.nan)
    if not row["local_no_worse"] and ipopt.status == "optimal":
        row["from_ipopt_J"] = rm.solve(problem, method="scp-local", initial_guess=ipopt.inputs).objective
    return row


def sensitivity(problems, reference) -> list:
    """The single start's reach against IPOPT for other first radii and models."""
    out = []
    variants = [("initial_radius", r) for r in (0.05, 0.1, 0.5, 1.0, 2.0)] + \
        [("model", m) for m in ("convexified", "gauss-newton")]
    for name, value in variants:
        reached = 0
        for problem, J in zip(problems, reference):
            option = value * problem.input_limits.v_lim if name == "initial_radius" else value
            reached += no_worse(rm.solve(problem, method="scp-local", initial_guess=problem.default_guess(),
                                         **{name: option}).objective, J)
        out.append((name, value, reached, len(problems)))
        print(f"  {name} = {value}: {reached}/{len(problems)}", file=sys.stderr, flush=True)
    return out


def report(rows, variants) -> str:
    lines = ["# Single-start quality on held-out transient fleets", "",
             f"`python benchmarks/quality/run.py` on {platform.machine()}, Python {platform.python_version()}, "
             f"relaxmpc {rm.__version__}. Families, starts and rule: the module docstring of `run.py`; J_a is no "
             f"worse than J_b when J_a <= J_b (1 + {NO_WORSE:g}). Every state of every row below is in "
             "`quality.csv`.", "",
             "| family | N | states | scp-local no worse than IPOPT | default scp no worse | IPOPT no worse than "
             "scp-local | scp-local iterations (median) |", "|---|---|---|---|---|---|---|"]
    for family in FAMILIES:
        for n in SIZES:
            part = [r for r in rows if r["family"] == family and r["n_robots"] == n]
            lines.append(f"| {family} | {n} | {len(part)} | {sum(r['local_no_worse'] for r in part)} | "
                         f"{sum(r['default_no_worse'] for r in part)} | {sum(r['ipopt_no_worse'] for r in part)} | "
                         f"{np.median([r['local_iterations'] for r in part]):.0f} |")
    total = len(rows)
    local = sum(r["local_no_worse"] for r in rows)
    default = sum(r["default_no_worse"] for r in rows)
    ipopt = sum(r["ipopt_no_worse"] for r in rows)
    lines += ["", f"**All states**: scp-local no worse than IPOPT on {local}/{total} ({100 * local / total:.1f} %), "
                  f"the default scp (three starts) on {default}/{total} ({100 * default / total:.1f} %); IPOPT no "
                  f"worse than scp-local on {ipopt}/{total} ({100 * ipopt / total:.1f} %).", ""]
    misses = [r for r in rows if not r["local_no_worse"]]
    stays = sum(no_worse(r["from_ipopt_J"], r["J_ipopt"]) and no_worse(r["J_ipopt"], r["from_ipopt_J"]) for r in misses)
    lines += [f"**The misses** ({len(misses)}): scp-local restarted from IPOPT's answer stays at IPOPT's J on "
              f"{stays} of them, so both answers are local minima, of different basins of the same start; the "
              "median excess of scp-local's J over IPOPT's on the misses is "
              + (f"{np.median([r['J_local'] / r['J_ipopt'] - 1 for r in misses]):.2%}" if misses else "-") + ".", "",
              "**Sensitivity of the single start** on the same states (scp-local no worse than IPOPT):", "",
              "| setting | value | no worse |", "|---|---|---|"]
    for name, value, reached, count in variants:
        unit = " v_lim" if name == "initial_radius" else ""
        lines.append(f"| {name} | {value}{unit} | {reached}/{count} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    rows, problems, reference = [], [], []
    for family, n, k, problem in all_states():
        row = dict(family=family, n_robots=n, state=k, **measure(problem))
        rows.append(row)
        problems.append(problem)
        reference.append(row["J_ipopt"])
        print(f"{family} N={n} #{k}: local {row['J_local']:.6g} default {row['J_default']:.6g} ipopt "
              f"{row['J_ipopt']:.6g}", file=sys.stderr, flush=True)
    write_table(HERE / "quality.csv", rows, COLUMNS, digits=10)
    text = report(rows, sensitivity(problems, reference))
    (HERE / "quality.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
