"""The reproduction of the paper's Section IV: Table II, Figs. 2-3, Table III with measurements,
the five-robot variant, the sensitivity study and the solve times per route."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np

from ..io import output_folder
from ..metrics import convergence_energy, convergence_index, shape_measures
from ..modelling.formation import Formation
from ..results import write_table
from ..runs import Run, run_all
from ..sim import Scenario, SinePath
from .scenarios import five_robot_scenario, section_iv_scenario

TABLE2_COLUMNS = ["strategy", "v_lim", "conv_time_s", "energy", "final_error_m", "max_leader_distance_m",
                  "mean_solve_ms"]
TIMING_COLUMNS = {"mean_solve_ms", "median_solve_ms", "p95_solve_ms", "wall_s"}
COMPUTE_BACKENDS = ("block", "daqp", "piqp", "clarabel", "osqp", "cvxpy-clarabel", "cvxpy-piqp", "cvxpy-osqp")


# ---------------------------------------------------------------------------- tables
def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    """A reproduction table: floats with 6 significant digits (deterministic columns are compared
    with the committed files by the tests)."""
    write_table(path, rows, columns, digits=6)


def table2_row(metrics: dict) -> dict:
    """A Table II row (strategy, v_lim, convergence time s, energy, final error m, max leader distance
    m, mean solve ms) from a run's metrics.
    """
    return {
        "strategy": metrics["strategy"], "v_lim": metrics["v_lim"], "conv_time_s": metrics["conv_time_s"],
        "energy": metrics["energy"], "final_error_m": metrics["final_error_m"],
        "max_leader_distance_m": metrics["max_leader_distance_m"],
        "mean_solve_ms": 1e3 * metrics["mean_solve_time_s"],
    }


def claims(rows: list[dict]) -> dict:
    """The paper's two claims evaluated on (strategy, v_lim) rows."""
    get = {(r["strategy"], r["v_lim"]): r for r in rows}
    d5, c5 = get[("distance", 5.0)], get[("centroid", 5.0)]
    d2, c2 = get[("distance", 2.3)], get[("centroid", 2.3)]
    claim1 = d5["conv_time_s"] < c5["conv_time_s"] and d5["energy"] < c5["energy"]
    claim2 = math.isfinite(d2["conv_time_s"]) and (
        not math.isfinite(c2["conv_time_s"]) or c2["conv_time_s"] > 2 * d2["conv_time_s"])
    return {"faster_and_cheaper_at_5": claim1, "holds_formation_at_2.3": claim2}


# ---------------------------------------------------------------------------- sensitivity
def sensitivity_configs() -> list[tuple[str, object, Scenario]]:
    """Each factor the paper leaves open, one value at a time around the SPEC defaults."""
    base = section_iv_scenario()
    configs: list[tuple[str, object, Scenario]] = []
    rng = np.random.default_rng(2024)
    for seed in range(6):
        p = base.initial_positions.copy()
        p[1:] += rng.uniform(-1.0, 1.0, size=(2, 2))
        configs.append(("initial positions", f"seed {seed}", base.with_(initial_positions=p)))
    for apex in (60, 75, 90, 105, 120):
        configs.append(("apex angle [deg]", apex,
                        base.with_(formation=Formation.isosceles(apex_deg=apex))))
    for ahead in (True, False):
        configs.append(("followers", "ahead" if ahead else "behind",
                        base.with_(formation=Formation.isosceles(ahead=ahead))))
    for amplitude in (0.0, 1.0, 2.0, 3.0):
        configs.append(("path amplitude [m]", amplitude, base.with_(path=SinePath(amplitude=amplitude))))
    return configs


THRESHOLDS = (0.02, 0.05, 0.1)


def sensitivity(workers=None, progress=True, cache: Path | None = None) -> list[dict]:
    """Rows (factor, value, strategy, v_lim, conv_time_s, energy, final_error_m) and the claims."""
    configs = sensitivity_configs()
    runs = [Run(sc.with_(v_lim=v), s, keep_log=True, tags={"factor": f, "value": val})
            for f, val, sc in configs for v in (5.0, 2.3) for s in ("distance", "centroid")]
    outs = run_all(runs, workers, progress, desc="sensitivity", cache=cache)
    rows = []
    for run, (metrics, log) in zip(runs, outs):
        row = {**run.tags, "strategy": run.strategy, "v_lim": run.scenario.v_lim,
               "conv_time_s": metrics["conv_time_s"], "energy": metrics["energy"],
               "final_error_m": metrics["final_error_m"]}
        rows.append(row)
        if run.tags["factor"] == "apex angle [deg]" and run.tags["value"] == 90:
            # the convergence threshold is applied to the SPEC-default runs after the fact
            for eps in THRESHOLDS:
                k = convergence_index(log.error, eps)
                rows.append({"factor": "threshold [m]", "value": eps, "strategy": run.strategy,
                             "v_lim": run.scenario.v_lim,
                             "conv_time_s": math.inf if k is None else float(log.times[k]),
                             "energy": convergence_energy(log.inputs, k),
                             "final_error_m": metrics["final_error_m"]})
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["factor"], r["value"]), []).append(r)
    for group in groups.values():
        verdict = claims(group)
        for r in group:
            r["claim_5"] = verdict["faster_and_cheaper_at_5"]
            r["claim_2.3"] = verdict["holds_formation_at_2.3"]
    return rows


SENSITIVITY_COLUMNS = ["factor", "value", "strategy", "v_lim", "conv_time_s", "energy", "final_error_m",
                       "claim_5", "claim_2.3"]


# ---------------------------------------------------------------------------- reproduction
def main_runs(workers=None, progress=True, cache: Path | None = None):
    """The four Table II runs (logs kept) and their rows."""
    runs = [Run(section_iv_scenario(v), s, keep_log=True) for v in (5.0, 2.3) for s in ("distance", "centroid")]
    outs = run_all(runs, workers, progress, desc="table II", cache=cache)
    logs = {(r.strategy, r.scenario.v_lim): log for r, (_, log) in zip(runs, outs)}
    return [table2_row(m) for m, _ in outs], logs


def five_robot_runs(workers=None, progress=True, cache: Path | None = None):
    """The four runs of the five-robot variant (logs kept) and their Table II rows."""
    runs = [Run(five_robot_scenario(v), s, keep_log=True) for v in (5.0, 2.3) for s in ("distance", "centroid")]
    outs = run_all(runs, workers, progress, desc="five robots", cache=cache)
    logs = {(r.strategy, r.scenario.v_lim): log for r, (_, log) in zip(runs, outs)}
    return [table2_row(m) for m, _ in outs], logs


def compute_rows(workers=None, progress=True, cache: Path | None = None) -> list[dict]:
    """Solve-time statistics per strategy and solver route on the v_lim = 5 paper run."""
    runs = [Run(section_iv_scenario(), s, backend=b) for b in COMPUTE_BACKENDS for s in ("distance", "centroid")]
    outs = run_all(runs, workers, progress, desc="solver routes", cache=cache)
    rows = []
    for run, (m, _) in zip(runs, outs):
        rows.append({"strategy": run.strategy, "backend": run.backend,
                     "mean_solve_ms": 1e3 * m["mean_solve_time_s"],
                     "median_solve_ms": 1e3 * m["median_solve_time_s"],
                     "p95_solve_ms": 1e3 * m["p95_solve_time_s"],
                     "mean_iterations": m["mean_iterations"], "mean_qp_iterations": m["mean_qp_iterations"],
                     "conv_time_s": m["conv_time_s"], "energy": m["energy"]})
    return rows


COMPUTE_COLUMNS = ["strategy", "backend", "mean_solve_ms", "median_solve_ms", "p95_solve_ms",
                   "mean_iterations", "mean_qp_iterations", "conv_time_s", "energy"]


def reproduce(out: Path, workers: int | None = None, progress: bool = True, certify: bool = False) -> dict:
    """Regenerate every table and figure of the paper's Section IV into ``out``, Table II by solve
    mode (:mod:`relaxmpc.paper.modes`: per sample Shor-RLT, then the global method where it does not
    certify; ``certify`` adds Gurobi's stage where installed and certifies the five-robot loop too,
    ``five_robot_certificates.csv``), the joint scan towards the paper's values
    (:mod:`relaxmpc.paper.match`), and the perspectives' experiments into ``out/extensions``
    (:mod:`relaxmpc.paper.extensions`).

    Finished runs are cached in ``out/.cache`` while the command runs, so a killed reproduction
    resumes; the cache is removed when everything is written.
    """
    from ..results import lock_folder

    out = output_folder(out)
    with lock_folder(out, "a reproduction"):
        return _reproduce(out, workers, progress, certify)


def _reproduce(out: Path, workers, progress: bool, certify: bool) -> dict:
    from ..studies import plotting
    from .report import write_reports

    cache = out / ".cache"
    rows, logs = main_runs(workers, progress, cache)
    write_csv(out / "table2.csv", rows, TABLE2_COLUMNS)
    for fig_name, v in (("fig2", 5.0), ("fig3", 2.3)):
        pair = [logs[("distance", v)], logs[("centroid", v)]]
        titles = [f"distance-based, v_lim = {v:g} m/s", f"centroid-position-based, v_lim = {v:g} m/s"]
        plotting.save(plotting.trajectories_figure(pair, titles), out / f"{fig_name}_trajectories")
        plotting.save(plotting.inputs_figure(pair, titles), out / f"{fig_name}_inputs")
    five_rows, five_logs = five_robot_runs(workers, progress, cache)
    write_csv(out / "five_robots.csv", five_rows, TABLE2_COLUMNS)
    plotting.save(plotting.trajectories_figure(
        [five_logs[("distance", 5.0)], five_logs[("centroid", 5.0)]],
        ["N = 5 distance-based, v_lim = 5 m/s", "N = 5 centroid-position-based, v_lim = 5 m/s"]),
        out / "five_robots")
    sens = sensitivity(workers, progress, cache)
    write_csv(out / "sensitivity.csv", sens, SENSITIVITY_COLUMNS)
    plotting.save(plotting.sensitivity_figure(sens), out / "sensitivity")
    compute = compute_rows(workers, progress, cache)
    write_csv(out / "compute.csv", compute, COMPUTE_COLUMNS)
    measures = {s: shape_measures(logs[(s, 5.0)]) for s in ("distance", "centroid")}
    measures_23 = {s: shape_measures(logs[(s, 2.3)]) for s in ("distance", "centroid")}
    summary = {"table2": rows, "claims": claims(rows), "five_robots": five_rows,
               "five_claims": claims(five_rows), "sensitivity": sens, "compute": compute,
               "measures": measures, "measures_2.3": measures_23}
    from .match import PAPER_MATCH_COLUMNS, paper_match
    from .modes import SAMPLE_COLUMNS, TABLE2_MODES_COLUMNS, certify_runs, table2_modes

    modes, samples = table2_modes(out, workers, progress, cache, certify=certify)
    write_csv(out / "table2_modes.csv", modes, TABLE2_MODES_COLUMNS)
    write_csv(out / "table2_certificates.csv", samples, SAMPLE_COLUMNS)
    summary["modes"], summary["certificates"] = modes, samples
    if certify:  # the five-robot loop's samples, by the same stages
        five = certify_runs({5.0: five_logs[("distance", 5.0)]}, out / "five_robot_certificates.json", True,
                            workers, progress)
        write_csv(out / "five_robot_certificates.csv", five, SAMPLE_COLUMNS)
        summary["five_certificates"] = five
    match_rows, match_summary = paper_match(workers, progress, cache)
    write_csv(out / "paper_match.csv", match_rows, PAPER_MATCH_COLUMNS)
    summary["paper_match"] = (match_rows, match_summary)
    from .extensions import run_extensions

    summary["extensions"] = run_extensions(out / "extensions", workers, progress, cache)
    write_reports(out, summary)
    shutil.rmtree(cache, ignore_errors=True)
    return summary
