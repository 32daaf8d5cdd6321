"""Time to certificate and final gap per sample: relaxmpc's branch and bound (``global``) beside
Gurobi and SCIP (where installed) and moment2 (at t = 0 only: 29-160 s a solve), in one process,
one thread each, on the paper's t = 0 problem, every 20th sample of both Table II closed loops
(multi-start, v_lim 5 and 2.3) and every 50th of the five-robot scenario's loop.

    python benchmarks/certify/run.py [time_limit_s]          # certify.csv, certify.md, certify.png
    python benchmarks/certify/run.py --sweep [time_limit_s]  # sweep.csv, sweep.md: ``global`` alone on
                                                             # all 400 Table II samples, two processes

A sample is certified when ``J - LB <= 1e-4 |J|`` or ``J - LB <= 1e-6`` with J the best answer of the
sample (the loop's SCP or any method's) and LB the method's bound.
"""
import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one thread per solver
    os.environ.setdefault(_name, "1")

import csv  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import relaxmpc as rm  # noqa: E402
from relaxmpc.paper.scenarios import five_robot_scenario, section_iv_scenario  # noqa: E402
from relaxmpc.relaxations.along import logged_sample  # noqa: E402
from relaxmpc.relaxations.result import certifies  # noqa: E402

HERE = Path(__file__).parent
COLUMNS = ["scenario", "k", "method", "status", "objective", "lower_bound", "best_J", "gap", "certified", "time_s",
           "nodes", "exact"]


def samples(every=(20, 20, 50)):
    for (name, scenario), step in zip((("paper-v5", section_iv_scenario(5.0, solve_mode="multi-start")),
                                       ("paper-v2.3", section_iv_scenario(2.3, solve_mode="multi-start")),
                                       ("five-robots", five_robot_scenario(5.0))), every):
        if not step:
            continue
        log = rm.simulate(scenario, "distance")
        for k in range(0, len(log.inputs), step):
            _, problem, answer = logged_sample(log, k)
            yield name, k, problem, answer


def main(limit: float):
    methods = ["global"] + [m for m in ("gurobi", "scip") if m in rm.METHODS]
    rows = []
    rm.certify(rm.paper.paper_problem(), time_limit=1)  # warm-up: the SCP heuristic's compiled kernels
    for name, k, problem, plan in samples():
        found = {}
        for method in methods:
            started = time.process_time()
            try:
                r = rm.solve(problem, method=method, time_limit=limit, initial_guess=plan)
            except rm.UnsupportedProblemError as exc:
                print(f"{name} {k} {method}: refused ({exc})", file=sys.stderr)
                continue
            found[method] = (r, time.process_time() - started)
        if name == "paper-v5" and k == 0:
            started = time.process_time()
            b = rm.bound(problem, "moment2")
            found["moment2"] = (b, time.process_time() - started)
        best = min([problem.objective(plan)] + [r.objective for m, (r, _) in found.items() if m != "moment2"
                                                and math.isfinite(r.objective)])
        for method, (r, seconds) in found.items():
            if method == "moment2":
                lb, status, J, nodes, exact = r.lower_bound, r.status, math.nan, 0, r.certified
            else:
                lb, status, J = r.stats.get("lower_bound", -math.inf), r.status, r.objective
                nodes, exact = r.stats.get("nodes", 0), bool(r.stats.get("exact", False))
            rows.append({"scenario": name, "k": k, "method": method, "status": status, "objective": J,
                         "lower_bound": lb, "best_J": best, "gap": (best - lb) / max(abs(best), 1e-8),
                         "certified": certifies(best, lb), "time_s": round(seconds, 3), "nodes": nodes,
                         "exact": exact})
            print(rows[-1], flush=True)
    with open(HERE / "certify.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    summary(rows, limit)
    figure(rows)


def summary(rows, limit):
    lines = [f"# Certificates per sample (time limit {limit:g} s, CPU seconds, one thread)", "",
             "| scenario | method | samples | certified | median time [s] | median gap | faster than Gurobi |",
             "|---|---|---|---|---|---|---|"]
    for scenario in dict.fromkeys(r["scenario"] for r in rows):
        for method in dict.fromkeys(r["method"] for r in rows):
            rs = [r for r in rows if r["scenario"] == scenario and r["method"] == method]
            if not rs:
                continue
            gurobi = {r["k"]: r for r in rows if r["scenario"] == scenario and r["method"] == "gurobi"}
            faster = [r for r in rs if r["certified"] and r["k"] in gurobi and
                      (not gurobi[r["k"]]["certified"] or r["time_s"] < gurobi[r["k"]]["time_s"])]
            lines.append(f"| {scenario} | {method} | {len(rs)} | {sum(r['certified'] for r in rs)} | "
                         f"{np.median([r['time_s'] for r in rs]):.2f} | {np.median([r['gap'] for r in rs]):.1e} | "
                         f"{len(faster) if method != 'gurobi' and gurobi else ''} |")
    (HERE / "certify.md").write_text("\n".join(lines) + "\n")


def figure(rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    labels = [f"{r['scenario']} k={r['k']}" for r in rows if r["method"] == "global"]
    for method, marker in (("global", "o"), ("gurobi", "s"), ("scip", "^")):
        rs = {f"{r['scenario']} k={r['k']}": r for r in rows if r["method"] == method}
        if not rs:
            continue
        x = [i for i, lab in enumerate(labels) if lab in rs]
        axes[0].semilogy(x, [rs[labels[i]]["time_s"] for i in x], marker, label=method, ms=4)
        axes[1].bar(method, np.mean([r["certified"] for r in rs.values()]))
    axes[0].set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
    axes[0].set_ylabel("CPU seconds (to certificate or limit)")
    axes[0].legend()
    axes[1].set_ylabel("certified fraction")
    fig.savefig(HERE / "certify.png", dpi=130)


# ---------------------------------------------------------------------------- the sweep
SWEEP_COLUMNS = ["scenario", "k", "status", "objective", "lower_bound", "certified", "time_s", "nodes", "exact"]


def _certify_one(item):
    name, k, problem, plan, limit = item
    started = time.process_time()
    r = rm.certify(problem, time_limit=limit, initial_guess=plan)
    lb = r.stats.get("lower_bound", -math.inf)
    return {"scenario": name, "k": k, "status": r.status, "objective": r.objective, "lower_bound": lb,
            "certified": certifies(r.objective, lb), "time_s": round(time.process_time() - started, 3),
            "nodes": r.stats.get("nodes", 0), "exact": bool(r.stats.get("exact", False))}


def _warm(_):
    rm.certify(rm.paper.paper_problem(), time_limit=1)  # the SCP heuristic's compiled kernels


def sweep(limit: float):
    """``global`` on every sample of both Table II loops, warm-started from the loop's plan."""
    from multiprocessing import get_context

    items = [(name, k, problem, plan, limit) for name, k, problem, plan in samples((1, 1, 0))]
    with get_context("spawn").Pool(2, initializer=_warm, initargs=(None,)) as pool:  # each worker warmed
        rows = pool.map(_certify_one, items, chunksize=4)
    with open(HERE / "sweep.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, SWEEP_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    times = np.array([r["time_s"] for r in rows])
    certified = np.array([r["certified"] for r in rows])
    lines = [f"# `global` on all {len(rows)} Table II samples (time limit {limit:g} s, CPU seconds, one thread)", "",
             "| loop | samples | certified | median time [s] | 90th percentile [s] | certified within 2 s |",
             "|---|---|---|---|---|---|"]
    for name in dict.fromkeys(r["scenario"] for r in rows):
        mine = [r for r in rows if r["scenario"] == name]
        t = np.array([r["time_s"] for r in mine])
        c = np.array([r["certified"] for r in mine])
        lines.append(f"| {name} | {len(mine)} | {c.sum()} | {np.median(t):.2f} | {np.quantile(t, 0.9):.2f} | "
                     f"{np.sum(c & (t <= 2))} |")
    lines.append(f"| both | {len(rows)} | {certified.sum()} ({certified.mean():.1%}) | {np.median(times):.2f} | "
                 f"{np.quantile(times, 0.9):.2f} | {np.sum(certified & (times <= 2))} |")
    (HERE / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "--sweep":
        sweep(float(args[1]) if len(args) > 1 else 10.0)
    else:
        main(float(args[0]) if args else 10.0)
