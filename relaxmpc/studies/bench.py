"""Performance benchmark: every method on the same closed-loop instances, in one process.

For each fleet size (minimally rigid graphs; complete graphs up to N = 10) the states of a short
closed loop driven by the default SCP are taken as instances, each with the warm start the loop
used. Every method solves each instance from that start; step times are wall-clock times of the
whole ``relaxmpc.solve`` call (median of repeats), speed-ups are against the bare CasADi call of
IPOPT on the same NLP (its wrapper, ``relaxmpc.solve(method="ipopt")``, is timed beside it), and
gaps are relative to IPOPT's objective. The transient family (:mod:`relaxmpc.studies.transient`) is
reported separately (:func:`write_transient_bench`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..io import atomic_write_text, output_folder
from ..modelling.formation import Formation, Graph
from ..results import write_table
from ..sim import paper_scenario, simulate
from ..sim.loop import mpc_problem
from ..solvers import METHODS, solve

BENCH_COLUMNS = ["n_robots", "graph", "method", "backend", "instances", "median_ms", "p90_ms", "speedup_vs_ipopt_raw",
                 "median_gap", "worst_gap", "worse_than_ipopt", "median_iterations"]


def bench_instances(n_robots: int, graph: str, count: int, seed: int = 0) -> list:
    """Closed-loop states (with their warm starts) for a fleet of ``n_robots``."""
    if n_robots == 3 and graph == "complete":
        scenarios = [paper_scenario(v_lim=v) for v in (5.0, 2.3)]
    else:
        edges = None if graph == "complete" else Graph.minimally_rigid(n_robots).edges
        formation = Formation.regular_polygon(n_robots, side=1.5, edges=edges)
        rng = np.random.default_rng(seed + n_robots)
        start = formation.positions + np.array([0.0, 1.0]) + rng.uniform(-0.5, 0.5, (n_robots, 2))
        start[0] = [0.0, 1.0]
        scenarios = [paper_scenario(formation=formation, initial_positions=start)]
    per = int(np.ceil(count / len(scenarios)))
    problems = []
    for sc in scenarios:
        steps = max(2 * per + 1, 8)
        log = simulate(sc.with_(duration=steps * sc.sample_time), "distance")
        for k in np.linspace(1, steps - 1, per).astype(int):
            plan = np.concatenate([log.plans[k - 1][1:], log.plans[k - 1][-1:]])
            problem, _ = mpc_problem(sc, "distance", k * sc.sample_time, log.positions[k], log.inputs[k - 1], plan)
            problems.append(problem)
    return problems[:count]


def _timed(problem, method, backend, repeats, **options):
    solve(problem, method=method, backend=backend, **options)  # warm caches (compiled QPs, NLPs)
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = solve(problem, method=method, backend=backend, **options)
        times.append(time.perf_counter() - start)
    return float(np.median(times)), result


SLOW = {"cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp"}  # timed once per instance


def methods_for(n_robots: int) -> list[tuple[str, str | None, dict]]:
    """What runs at each size: everything small; the slow CVXPY routes and SLSQP where they
    finish in reasonable time (OSQP at 1e-10 needs thousands of iterations per QP). ``scp`` is
    the default three-start SCP; ``scp-local`` the single start (the closed loop's
    warm-started step, from the same start as IPOPT); ``ipopt-raw`` the bare CasADi call of the
    same NLP, beside IPOPT through ``relaxmpc.solve``."""
    one = {"starts": 1}
    entries = [("scp", None, {}), ("scp-local", None, {}), ("scp-gn", None, one)]
    if n_robots <= 10:
        entries += [("scp-local", "cvxpy-clarabel", {}), ("scp-local", "cvxpy-piqp", {}), ("slsqp", None, {})]
    if n_robots <= 5:
        entries.append(("scp-local", "cvxpy-osqp", {}))
    entries += [("ipopt", None, {"tol": 1e-8}), ("ipopt-raw", None, {"tol": 1e-8})]
    return entries


class _RawResult:
    """What the benchmark reads from a result, for the raw CasADi call."""

    def __init__(self, problem, out, solver):
        stats = solver.stats()
        self.objective = problem.objective(np.array(out["x"]).reshape(-1)[: problem.n_vars])
        self.iterations = int(stats["iter_count"])
        self.solver = "ipopt (raw CasADi call)"


def _timed_raw(problem, repeats, tol):
    from ..solvers import ipopt

    call = ipopt.raw_call(problem, problem.default_guess().reshape(-1), tol=tol)
    call()
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), _RawResult(problem, out, call.solver)


def run_bench(sizes=None, progress: bool = True, family: str = "steady", extra=None) -> list[dict]:
    """Benchmark rows, one per (size, graph, method, backend); ``family="transient"`` runs the hard
    transient family (:mod:`relaxmpc.studies.transient`); ``extra`` adds method entries (e.g. plug-ins)."""
    if family == "transient":
        from .transient import run_transient_bench

        return run_transient_bench(sizes, progress=progress, extra=extra)
    sizes = sizes or (3, 5, 10, 20, 50)
    cases = []
    for n in sizes:
        for graph in ("minimally-rigid", "complete"):
            if graph == "complete" and n > 10:
                continue
            if graph == "minimally-rigid" and n == 3:
                continue  # the triangle is both
            count = 20 if n == 3 else (10 if n <= 5 else (6 if n <= 10 else 4))
            cases.append((n, graph, count))
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(cases), desc="bench", unit="size")
    for n, graph, count in cases:
        problems = bench_instances(n, graph, count)
        repeats = 5 if n <= 5 else (3 if n <= 10 else 1)
        results = {}
        for method, backend, options in methods_for(n) + [(e.method, e.backend, {}) for e in (extra or [])]:
            reps = 1 if backend in SLOW else repeats
            if method == "ipopt-raw":
                if "ipopt" in METHODS:
                    results[(method, backend)] = [_timed_raw(p, reps, options["tol"]) for p in problems]
                continue
            results[(method, backend)] = [_timed(p, method, backend, reps, **options) for p in problems]
        ipopt = results[("ipopt-raw", None)] if ("ipopt-raw", None) in results else results[("ipopt", None)]
        ipopt_time = np.median([t for t, _ in ipopt])
        for (method, backend), outs in results.items():
            times = np.array([t for t, _ in outs])
            gaps = np.array([(r.objective - i.objective) / max(1.0, i.objective)
                             for (_, r), (_, i) in zip(outs, ipopt)])
            rows.append({
                "n_robots": n, "graph": graph, "method": method,
                "backend": backend or outs[0][1].solver, "instances": len(outs),
                "median_ms": 1e3 * float(np.median(times)), "p90_ms": 1e3 * float(np.percentile(times, 90)),
                "speedup_vs_ipopt_raw": float(ipopt_time / np.median(times)),
                "median_gap": float(np.median(gaps)), "worst_gap": float(np.max(gaps)),
                "worse_than_ipopt": int(np.sum(gaps > 1e-6)),
                "median_iterations": float(np.median([r.iterations for _, r in outs])),
            })
        if bar:
            bar.update()
    if bar:
        bar.close()
    return rows


def simulation_timing(repeats: int = 3) -> dict:
    """Wall time of the 200-step paper simulation per strategy (median of repeats)."""
    out = {}
    for strategy in ("distance", "centroid"):
        simulate(paper_scenario(duration=0.5), strategy)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            simulate(paper_scenario(), strategy)
            times.append(time.perf_counter() - start)
        out[strategy] = float(np.median(times))
    return out


TRANSIENT_COLUMNS = ["sweep", "n_robots", "graph", "sample", "prediction_horizon", "control_horizon", "n_vars",
                     "n_edges", "method", "label", "status", "time_ms", "objective", "ipopt_objective", "gap_vs_ipopt",
                     "no_worse", "speedup_vs_ipopt_raw", "iterations"]


def write_transient_bench(rows: list[dict], out: Path) -> str:
    """bench.csv (every state and solver), scaling.png and the summary table (returned, and in
    bench.txt): per fleet size the median times, the median speed-up of single-start SCP over the
    raw IPOPT call, how many of its answers are no worse than IPOPT's, and the fitted exponents."""
    import datetime
    import math

    from . import plotting
    from .transient import NO_WORSE, exponents, machine, summary

    out = output_folder(out)
    write_table(out / "bench.csv", rows, TRANSIENT_COLUMNS, digits=6)
    table = summary(rows)
    names = [("scp-local", "SCP"), ("ipopt-raw", "IPOPT raw"), ("ipopt", "IPOPT wrapper"), ("fatrop", "FATROP staged")]
    names = [(k, v) for k, v in names if any(f"{k}_ms" in t for t in table)]

    def ms(v):
        return f"{v:.1f}" if v >= 10 or not math.isfinite(v) else f"{v:.2f}"

    lines = [f"transient family, {datetime.date.today().isoformat()}, {machine()}",
             "| N | states | " + " | ".join(f"{label} ms" for _, label in names)
             + " | SCP speed-up vs IPOPT raw | SCP J no worse | SCP iterations |",
             "|---" * (len(names) + 5) + "|"]
    for t in table:
        lines.append(f"| {t['n_robots']} | {t['states']} | "
                     + " | ".join(ms(t.get(f"{k}_ms", math.nan)) for k, _ in names)
                     + f" | {t['speedup']:.1f}x | {t['no_worse']}/{t['states']} | {t['scp_iterations']:.0f} |")
    total = sum(t["states"] for t in table)
    better = sum(t["no_worse"] for t in table)
    e = exponents(rows)
    lines += ["", f"SCP J no worse than IPOPT's (below J_ipopt (1 + {NO_WORSE:g})): {better}/{total} "
              f"({100 * better / max(1, total):.0f} %)",
              f"fitted exponents of the median SCP time: N^{e['N']:.2f} (N >= 10), Nc^{e['Nc']:.2f}, Np^{e['Np']:.2f} "
              "(N = 50)"]
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.txt", text)
    plt = plotting.plt
    fig, ax = plt.subplots(figsize=(6.0, 4.0), constrained_layout=True)
    for (key, label), style in zip(names, ("-o", "--s", ":^", "-.d")):
        pts = [(t["n_robots"], t.get(f"{key}_ms", math.nan)) for t in table]
        pts = [p for p in pts if math.isfinite(p[1])]
        if len(pts) > 1:
            ax.loglog(*zip(*pts), style, ms=4, lw=1, label=label)
    ax.set_xlabel("number of robots N")
    ax.set_ylabel("median solve time [ms] (transient states)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    plotting.save_png(fig, out / "scaling.png")
    return text


def write_bench(rows: list[dict], sim: dict, out: Path, family: str = "steady") -> str:
    """bench.csv, scaling.png and the printed table (returned)."""
    from . import plotting

    if family == "transient":
        return write_transient_bench(rows, out)
    out = output_folder(out)
    write_table(out / "bench.csv", rows, BENCH_COLUMNS, digits=6)
    plt = plotting.plt
    fig, ax = plt.subplots(figsize=(6.4, 4.2), constrained_layout=True)
    for (method, backend) in dict.fromkeys((r["method"], r["backend"]) for r in rows):
        for graph, style in (("minimally-rigid", "-o"), ("complete", "--s")):
            pts = sorted((r["n_robots"], r["median_ms"]) for r in rows if r["method"] == method
                         and r["backend"] == backend and (r["graph"] == graph or r["n_robots"] == 3))
            if len(pts) > 1:
                ax.loglog(*zip(*pts), style, ms=4, lw=1, label=f"{method}:{backend} ({graph})")
    ax.set_xlabel("number of robots N")
    ax.set_ylabel("median MPC step time [ms]")
    ax.axhline(50, color="0.5", lw=0.6, ls=":")
    ax.legend(fontsize=6, ncol=2)
    plotting.save_png(fig, out / "scaling.png")
    import datetime

    from .transient import machine

    lines = [f"steady family, {datetime.date.today().isoformat()}, {machine()}",
             f"{'N':>3} {'graph':>15} {'method':>11} {'backend':>15} {'median ms':>10} {'x IPOPT raw':>11} "
             f"{'worst gap':>10} {'worse':>5} {'iters':>5}"]
    for r in rows:
        lines.append(f"{r['n_robots']:>3} {r['graph']:>15} {r['method']:>11} {r['backend']:>15} "
                     f"{r['median_ms']:>10.3f} "
                     f"{r['speedup_vs_ipopt_raw']:>11.2f} {r['worst_gap']:>10.1e} {r['worse_than_ipopt']:>5} "
                     f"{r['median_iterations']:>5.0f}")
    lines.append(f"200-step paper simulation: distance {sim['distance']:.2f} s, centroid {sim['centroid']:.2f} s")
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.txt", text)
    return text
