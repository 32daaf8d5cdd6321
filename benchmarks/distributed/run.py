"""Per-robot compute of the distributed distance MPC against the fleet size: the local solve times
at N = 10 and N = 50 on the transient grid family (benchmarks/distributed/scaling.md).

Each state is solved by the fleet (in-process, so that every local solve is timed alone on one
core), ten rounds of each scheme from the previous inputs held; the centralized scp-local solve
of the same state is timed beside it. States: ``relaxmpc.studies.transient.transient_problem`` on
grids, seeds 100-105 (not the study's).

    python benchmarks/distributed/run.py
"""

from __future__ import annotations

import gc
import platform
import time
from pathlib import Path

import numpy as np

import relaxmpc as rm
from relaxmpc.distributed import DistributedController, DistributedSettings
from relaxmpc.results import write_table
from relaxmpc.studies.transient import grid_formation, transient_problem

HERE = Path(__file__).resolve().parent
SIZES = (10, 50)
SEEDS = range(100, 106)
SCHEMES = ("admm", "gauss-seidel", "jacobi")


def measure(n: int, scheme: str) -> dict:
    formation = grid_formation(n)
    degree = max(len([e for e in formation.graph.edges if i in e]) for i in range(n))
    times, largest, central = [], [], []
    for seed in SEEDS:
        problem = transient_problem(formation, seed)
        controller = DistributedController(DistributedSettings(coordination=scheme, rounds=10, measure_gap=False))
        controller(problem)  # the first call loads the compiled kernels: not timed
        gc.collect()
        stats = controller(problem).stats["distributed"]
        times += controller.fleet.traffic.solve_times
        largest.append(stats["max_local_solve_s"])
        controller.close()
        rm.solve(problem, method="scp-local")
        started = time.process_time()
        rm.solve(problem, method="scp-local")
        central.append(time.process_time() - started)
    t = 1e3 * np.asarray(times)
    return {"n_robots": n, "coordination": scheme, "max_degree": degree, "local_solves": t.size,
            "median_local_ms": float(np.median(t)), "p95_local_ms": float(np.percentile(t, 95)),
            "largest_per_sample_ms": 1e3 * float(np.median(largest)), "max_local_ms": float(t.max()),
            "central_scp_local_ms": 1e3 * float(np.median(central))}


def main() -> None:
    rows = [measure(n, s) for s in SCHEMES for n in SIZES]
    columns = list(rows[0])
    write_table(HERE / "scaling.csv", rows, columns, digits=4)
    lines = ["# Per-robot compute against fleet size", "",
             f"`python benchmarks/distributed/run.py` on {platform.processor() or platform.machine()}, "
             f"Python {platform.python_version()}. Local solve wall times of 10 rounds on 6 transient grid "
             "states per size (seeds 100-105), after one untimed call; the centralized scp-local solve of the "
             "same states (CPU time, median) beside them. *Largest per sample* is the largest local solve "
             "of one fleet solve (all robots, all rounds; what `distributed.csv` logs per sample), median over the "
             "states; *max* is the single slowest solve of all, which one pause of the machine sets.", "",
             "| N | scheme | max degree | local solves | median [ms] | p95 [ms] | largest per sample [ms] | "
             "max [ms] | central [ms] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['n_robots']} | {r['coordination']} | {r['max_degree']} | {r['local_solves']} | "
                     f"{r['median_local_ms']:.2f} | {r['p95_local_ms']:.2f} | {r['largest_per_sample_ms']:.2f} | "
                     f"{r['max_local_ms']:.2f} | "
                     f"{r['central_scp_local_ms']:.1f} |")
    lines += ["", "Ratios N = 50 / N = 10:", ""]
    for s in SCHEMES:
        a, b = (next(r for r in rows if r["coordination"] == s and r["n_robots"] == n) for n in SIZES)
        lines.append(f"- {s}: largest per sample {b['largest_per_sample_ms'] / a['largest_per_sample_ms']:.2f}x, "
                     f"max {b['max_local_ms'] / a['max_local_ms']:.2f}x, p95 "
                     f"{b['p95_local_ms'] / a['p95_local_ms']:.2f}x, median "
                     f"{b['median_local_ms'] / a['median_local_ms']:.2f}x (centralized: "
                     f"{b['central_scp_local_ms'] / a['central_scp_local_ms']:.1f}x)")
    (HERE / "scaling.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
