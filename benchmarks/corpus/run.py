"""The solved-problem corpus over every QP route: record the step QPs of real SCP runs, solve each
with every registered route, compare with Clarabel at tight tolerance, write ``corpus.csv`` (one
row per QP and route) and ``summary.md`` beside this script.

    python benchmarks/corpus/run.py [full|small]
"""
import math
import sys
import time
from pathlib import Path

import numpy as np

from relaxmpc.qp.routes import ROUTES
from relaxmpc.results import write_table
from relaxmpc.studies.corpus import solve_all, standard_corpus

HERE = Path(__file__).parent
COMPILED = ("block", "block-activeset", "block-dual", "block-ipm")
SLOW = {"cvxpy-clarabel": 64, "cvxpy-piqp": 64, "cvxpy-osqp": 64, "block-dual": 64, "daqp": 200, "osqp": 400}
SLOW_ROWS = {"daqp": 400, "osqp": 500, "cvxpy-clarabel": 400, "cvxpy-piqp": 400, "cvxpy-osqp": 400}
KKT_TARGET = 1e-8


def main(scale: str = "full") -> None:
    started = time.perf_counter()
    corpus = standard_corpus(scale)
    recorded = time.perf_counter() - started
    routes = [name for name in ROUTES.names() if name != "corpus-recorder"]
    print(f"{len(corpus)} QPs recorded in {recorded:.0f} s", flush=True)

    def progress(i, n):
        if i % 50 == 0:
            print(f"  QP {i}/{n}, {time.perf_counter() - started:.0f} s", flush=True)

    rows = solve_all(corpus, routes, max_vars=SLOW, progress=progress, max_rows=SLOW_ROWS, kkt_max_vars=200)
    columns = ["qp", "family", "n", "rows", "route", "status", "solved_by", "objective_gap", "step_error",
               "violation", "kkt", "same_active_set", "time_s"]
    write_table(HERE / "corpus.csv", rows, columns, digits=6)
    families: dict[str, int] = {}
    for item in corpus:
        key = item.family.split("-N")[0] if item.family.startswith("transient") else item.family
        families[key] = families.get(key, 0) + 1
    sizes = sorted({item.qp.n for item in corpus})
    lines = [f"# Step-QP corpus ({scale})", "",
             f"{len(corpus)} QPs ({recorded:.0f} s to record) from real SCP runs, n = {sizes[0]} … {sizes[-1]} "
             "variables; every route against Clarabel (tight tolerance). KKT residual (up to 200 variables): "
             "the largest of the "
             "violation and the stationarity residual for the best non-negative multipliers on the active "
             "constraints, relative to max(1, ‖q‖∞), computed from the answer alone. Slow routes only get "
             f"QPs of at most {SLOW['cvxpy-clarabel']} variables; the norm-set (cone) QPs have no KKT "
             "residual here; DAQP (dense) gets QPs of at most 200 variables and 400 constraint rows, OSQP "
             "400 variables and 500 rows.", "", "| family | QPs |",
             "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in sorted(families.items())]
    lines += ["", "| route | given | solved | by itself | fell back | failed | refused | KKT ≤ 1e-8 | "
              "max KKT | max objective gap | same active set |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for route in routes:
        mine = [r for r in rows if r["route"] == route]
        given = [r for r in mine if r["status"] != "refused"]
        solved = [r for r in given if r["status"] in ("optimal", "optimal_inaccurate")]
        itself = [r for r in solved if r["solved_by"] == route or (route == "block" and r["solved_by"] in COMPILED)]
        kkts = [r["kkt"] for r in solved if math.isfinite(r["kkt"])]
        gaps = [abs(r["objective_gap"]) for r in solved if math.isfinite(r["objective_gap"])]
        same = [r["same_active_set"] for r in solved if math.isfinite(r["same_active_set"])]
        lines.append(
            f"| {route} | {len(given)} | {len(solved)} | {len(itself)} | {len(solved) - len(itself)} | "
            f"{len(given) - len(solved)} | {len(mine) - len(given)} | "
            f"{sum(k <= KKT_TARGET for k in kkts)}/{len(kkts)} | {max(kkts, default=math.nan):.1e} | "
            f"{max(gaps, default=math.nan):.1e} | {np.mean(same) if same else math.nan:.3f} |")
    lines += ["", f"Written in {time.perf_counter() - started:.0f} s."]
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "full")
