"""Run every method on the same instances and say how they differ, with IPOPT as the reference.

Writes ``results.csv`` (one row per instance and requested entry ``method[:backend]``),
``summary.md``, ``profile.png`` (Dolan-Moré performance profiles of solve time) and
``convergence.png`` (J - J* per iteration). Rows are saved after every instance and a rerun skips
what is already there; a bad instance file is reported (file and field), skipped, and the rest
still run.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError, RelaxmpcError, UnsupportedProblemError
from ..instances import load_instance
from ..io import atomic_write_text, output_folder, parse_json, read_text
from ..optimality import stationarity_residual
from ..relaxations.result import CERTIFY_ABS_GAP, CERTIFY_GAP, certifies, relative_gap
from ..results import ResultsTable, lock_folder, numeric, read_table, write_table
from ..solvers import METHODS, solve
from .instance_sets import read_manifest

RESULT_COLUMNS = ["instance", "source", "n_robots", "entry", "method", "backend", "status", "objective", "best_known",
                  "gap", "violation", "stationarity", "iterations", "qp_iterations", "solve_time_s"]
RUN_COLUMNS = [c for c in RESULT_COLUMNS if c not in ("best_known", "gap")]
REACHED = 1e-6  # gap below which an answer "reaches the best known value"
SHIFT = 0.010  # shifted geometric mean shift (s)


@dataclass(frozen=True)
class Entry:
    """A method and, optionally, the QP route it runs on."""

    method: str
    backend: str | None = None

    @property
    def label(self) -> str:
        """``method`` or ``method:backend``, as in ``--methods`` and the ``entry`` column."""
        return self.method if self.backend is None else f"{self.method}:{self.backend}"


# the default SCP (three starts), then every QP route on one SCP path from the given start
# ("scp-local", like-for-like with the other local methods), the variants, and the references
DEFAULT_ENTRIES = [Entry("scp"),
                   *(Entry("scp-local", b) for b in ("block", "daqp", "piqp", "clarabel", "osqp", "cvxpy-clarabel",
                                                     "cvxpy-piqp", "cvxpy-osqp")),
                   Entry("scp-convex"), Entry("scp-gn"), Entry("scp-multistart"), Entry("slsqp"), Entry("ipopt"),
                   Entry("fatrop")]


def default_entries() -> list[Entry]:
    """:data:`DEFAULT_ENTRIES` (the registered ones), then every other registered method (plug-ins
    included), so that the default comparison leaves no method out without saying so."""
    entries = [e for e in DEFAULT_ENTRIES if e.method in METHODS]
    listed = {e.method for e in entries}
    return entries + [Entry(name) for name in METHODS.names() if name not in listed]


def parse_methods(text: str | None) -> list[Entry]:
    """``"scp:piqp,ipopt"`` -> entries (methods and backends checked now, before any work);
    None -> every registered default entry."""
    from ..qp import ROUTES

    if not text:
        return default_entries()
    entries = []
    for item in text.split(","):
        method, _, backend = item.strip().partition(":")
        METHODS.lookup(method, "--methods")
        if backend:
            ROUTES.lookup(backend, "--methods")
            if not METHODS[method].uses_backend:
                raise InvalidInputError("--methods", f"method {method!r} does not use a QP route")
        entries.append(Entry(method, backend or None))
    return entries


def best_known(problem, seed: int = 0) -> float:
    """The best-known J*: IPOPT from the given start, zero and seeded random starts."""
    if "ipopt" in METHODS:
        return solve(problem, method="ipopt", starts="best", seed=seed).objective
    return solve(problem, method="slsqp").objective  # pragma: no cover - without CasADi


def run_entry(problem, entry: Entry) -> tuple[dict, list[float]]:
    """Solve ``problem`` with one entry: ``(row, objective history)``, the row holding status, J, the
    constraint violation and the projected-gradient residual of the answer (both computed
    independently of the method), iterations and wall time (s).
    """
    result = solve(problem, method=entry.method, backend=entry.backend)
    row = {"entry": entry.label, "method": entry.method, "backend": entry.backend or result.solver,
           "status": result.status, "objective": result.objective,
           "violation": problem.constraint_violation(result.inputs),
           "stationarity": stationarity_residual(problem, result.inputs) if np.all(np.isfinite(result.inputs))
           else math.inf,
           "iterations": result.iterations, "qp_iterations": result.qp_iterations,
           # wall time of the whole call, the same measure for every method (a method's own
           # solve_time counts different things: QP time for SCP, the NLP call for IPOPT)
           "solve_time_s": result.wall_time or result.solve_time}
    history = [h["objective"] for h in result.history if h.get("accepted", True)]
    return row, history


def instance_path(instances: Path, name: str) -> Path:
    """``instances/name``, refusing a manifest entry that leaves the folder."""
    root = instances.resolve()
    path = (root / name).resolve()
    if root not in path.parents:
        raise InvalidInputError("manifest.csv", f"instance file {name!r} lies outside {str(instances)!r}")
    return path


def compare(instances: Path, out: Path, entries: list[Entry] | None = None, progress: bool = True,
            limit: int | None = None, bounds: str | None = None) -> list[dict]:
    """Run ``entries`` on every instance of ``instances``; resumable; returns the result rows.

    With ``bounds`` (a relaxation name) every instance is also bounded from below and each answer
    gets ``lower_bound`` and the relative ``certified_gap = (J - LB) / |J|``. Bad instances are listed
    in ``skipped.csv`` and in the summary (see :func:`skipped`).
    """
    instances = Path(instances)
    if not instances.is_dir():
        raise InvalidInputError("--instances", f"{str(instances)!r} is not a directory")
    out = output_folder(out)
    chosen = bool(entries)
    entries = entries or parse_methods(None)
    if bounds:
        from ..relaxations import check_relaxation

        check_relaxation(bounds)
    manifest = read_manifest(instances)[:limit]
    if not manifest:
        raise InvalidInputError("--instances", f"no instance files in {str(instances)!r}")
    with lock_folder(out, "comparison results"):
        return _compare(instances, out, entries, progress, manifest, bounds, chosen)


def _compare(instances, out, entries, progress, manifest, bounds, chosen=True):
    results = ResultsTable(out / "results.csv", RUN_COLUMNS, ("instance", "entry"),
                           numeric("objective", "violation", "iterations", "solve_time_s")).load()
    best_table = ResultsTable(out / "best_known.csv", ["instance", "best_known"], ("instance",),
                              numeric("best_known")).load()
    best = {r["instance"]: float(r["best_known"]) for r in best_table.rows()}
    bound_table = None
    lower = {}
    if bounds:
        bound_table = ResultsTable(out / f"bounds_{bounds}.csv", ["instance", "n_robots", "lower_bound", "certified",
                                                                  "bound_time_s"], ("instance",),
                                   numeric("lower_bound")).load()
        lower = {r["instance"]: r for r in bound_table.rows()}
    hist_path = out / "histories.json"
    histories = {}
    if hist_path.exists():
        try:
            histories = parse_json(read_text(hist_path), "histories.json")
        except InvalidInputError:
            histories = {}
    representative = _representatives(manifest)
    skipped: list[dict] = []
    refusals: dict[str, str] = {}
    iterator = manifest
    if progress:
        from tqdm import tqdm

        iterator = tqdm(manifest, desc="compare", unit="instance")
    for item in iterator:
        name = item["id"]
        try:
            path = instance_path(instances, item["file"])
            problem = load_instance(path)
        except InvalidInputError as exc:
            skipped.append({"instance": name, "file": item.get("file", ""), "field": exc.field, "error": exc.problem})
            continue
        if name not in best:
            best[name] = best_known(problem)
            best_table.add({"instance": name, "best_known": best[name]})
        if bounds and name not in lower:
            from ..relaxations import RELAXATIONS, bound

            usable = bounds if problem.input_set in RELAXATIONS[bounds].capabilities.input_sets else "shor"
            try:
                b = bound(problem, usable)
                lower[name] = {"instance": name, "lower_bound": b.lower_bound, "certified": str(b.certified),
                               "bound_time_s": b.solve_time, "n_robots": item.get("n_robots", "")}
            except RelaxmpcError as exc:
                lower[name] = {"instance": name, "lower_bound": -math.inf, "certified": "False", "bound_time_s": 0.0,
                               "n_robots": item.get("n_robots", "")}
                skipped.append({"instance": name, "file": item.get("file", ""), "field": "--bounds",
                                "error": str(exc)})
            bound_table.add(lower[name])
            lower[name] = {k: str(v) for k, v in lower[name].items()}
        new = False
        for entry in entries:
            if results.has(name, entry.label):
                continue
            try:
                row, history = run_entry(problem, entry)
            except UnsupportedProblemError as exc:
                if chosen:  # a method the user asked for refuses this problem: a row says so
                    row = _refused_row(entry)
                    history = []
                    skipped.append({"instance": name, "file": item.get("file", ""), "field": entry.label,
                                    "error": str(exc)})
                else:  # the default set: every method that accepts the problem; the others are listed
                    refusals.setdefault(entry.label, str(exc))
                    continue
            except RelaxmpcError as exc:  # the method failed on this problem: a row says so
                row = _refused_row(entry)
                history = []
                skipped.append({"instance": name, "file": item.get("file", ""), "field": entry.label,
                                "error": str(exc)})
            row.update(instance=name, source=item.get("source", ""), n_robots=item.get("n_robots") or problem.n_robots)
            if name in representative:
                histories.setdefault(name, {})[entry.label] = history
            results.add(row, write=False)
            new = True
        if new:
            results.write()
            atomic_write_text(hist_path, json.dumps(histories))
    final = finalize(results.rows(), best, lower)
    columns = RESULT_COLUMNS + (["lower_bound", "certified_gap"] if bounds else [])
    write_table(out / "results.csv", final, columns)
    write_table(out / "skipped.csv", skipped, ["instance", "file", "field", "error"])
    write_table(out / "refused.csv", [{"entry": k, "reason": v} for k, v in refusals.items()], ["entry", "reason"])
    text = summary_markdown(final, entries, skipped)
    if refusals:
        text += "\n## Left out of the default method set\n\nThese registered methods refuse (some of) the " \
                "instances, so they have no rows for them:\n\n" + \
                "".join(f"- `{k}`: {' '.join(v.split())[:200]}\n" for k, v in refusals.items())
    if bounds:
        text += bounds_markdown(final, lower, bounds)
    atomic_write_text(out / "summary.md", text)
    plot_profile(final, out / "profile.png")
    plot_convergence(histories, best, out / "convergence.png")
    return final


def _refused_row(entry: Entry) -> dict:
    return {"entry": entry.label, "method": entry.method, "backend": entry.backend or "",
            "status": "invalid_input", "objective": math.nan, "violation": math.inf,
            "stationarity": math.inf, "iterations": 0, "qp_iterations": 0, "solve_time_s": 0.0}


def refused(out: Path) -> list[dict]:
    """The default methods left out because they refuse the instances (``refused.csv``: entry and
    the first reason)."""
    return read_table(Path(out) / "refused.csv")


def skipped(out: Path) -> list[dict]:
    """The instances a comparison skipped (bad files, refused methods), from ``skipped.csv``."""
    return read_table(Path(out) / "skipped.csv")


def _representatives(manifest: list[dict], per_source: int = 2) -> set[str]:
    chosen, seen = set(), {}
    for item in manifest:
        key = (item.get("source"), item.get("n_robots"))
        try:
            sample = int(item.get("sample") or 1)
        except ValueError:
            sample = 1
        if seen.get(key, 0) < per_source and sample != 0:
            chosen.add(item["id"])
            seen[key] = seen.get(key, 0) + 1
    return chosen


def finalize(rows: list[dict], best: dict[str, float], lower: dict | None = None) -> list[dict]:
    """Best known ``J* = min(IPOPT best-known, every feasible answer)``; ``gap = (J - J*) / max(1, J*)``;
    with bounds, the relative ``certified_gap = (J - LB) / |J|`` (empty when the bound is not
    certified)."""
    star = dict(best)
    for r in rows:
        if float(r["violation"]) <= 1e-6 and r["status"] not in ("solver_error", "invalid_input") \
                and math.isfinite(float(r["objective"])):
            star[r["instance"]] = min(star.get(r["instance"], math.inf), float(r["objective"]))
    out = []
    for r in rows:
        j_star = star.get(r["instance"], math.nan)
        J = float(r["objective"])
        gap = (J - j_star) / max(1.0, j_star) if math.isfinite(J) else math.inf
        row = {**r, "best_known": j_star, "gap": gap}
        if lower:
            b = lower.get(r["instance"])
            if b is not None:
                row["lower_bound"] = b["lower_bound"]
                row["certified_gap"] = (relative_gap(J, float(b["lower_bound"]))
                                        if b["certified"] == "True" and math.isfinite(J) else "")
        out.append(row)
    return out


def bounds_markdown(rows: list[dict], lower: dict, relaxation: str) -> str:
    """Certified answers per method, and the relaxation's tightness by fleet size."""
    lines = ["", f"## Certificates ({relaxation})", "",
             f"An answer is *certified globally optimal* when `J - LB <= {CERTIFY_GAP:g} |J|` or `J - LB <= "
             f"{CERTIFY_ABS_GAP:g}` and the bound's solve passed the accuracy check.", "",
             "| method | backend | certified optimal | median certified gap |", "|---|---|---|---|"]
    for entry in dict.fromkeys(r["entry"] for r in rows):
        rs = [r for r in rows if r["entry"] == entry]
        gaps = [float(r["certified_gap"]) for r in rs if r.get("certified_gap") not in ("", None)]
        cert = sum(certifies(float(r["objective"]), float(r["lower_bound"])) for r in rs
                   if r.get("certified_gap") not in ("", None))  # a bound above J certifies nothing
        lines.append(f"| {rs[0]['method']} | {rs[0]['backend']} | {cert}/{len(rs)} "
                     f"| {np.median(gaps) if gaps else float('nan'):.2e} |")
    star = {r["instance"]: float(r["best_known"]) for r in rows}
    lines += ["", "Tightness: relative gap `(J* - LB) / max(1, J*)` between the best known value and the bound.", "",
              "| fleet size | instances | certified bounds | median gap | worst gap |", "|---|---|---|---|---|"]
    for n in sorted({b["n_robots"] for b in lower.values()}):
        bs = [b for b in lower.values() if b["n_robots"] == n and b["instance"] in star]
        gaps = [(star[b["instance"]] - float(b["lower_bound"])) / max(1.0, star[b["instance"]]) for b in bs]
        if gaps:
            lines.append(f"| N = {n} | {len(bs)} | {sum(b['certified'] == 'True' for b in bs)} "
                         f"| {np.median(gaps):.2e} | {np.max(gaps):.2e} |")
    return "\n".join(lines) + "\n"


def shifted_geomean(times, shift: float = SHIFT) -> float:
    """Shifted geometric mean ``exp(mean(log(t + shift))) - shift`` of times in seconds (the usual
    solver-benchmark average; ``shift`` in seconds).
    """
    times = np.asarray(times, dtype=float)
    return float(np.exp(np.mean(np.log(times + shift))) - shift)


def summary_table(rows: list[dict]) -> list[dict]:
    """One row per entry: instances, share reaching the best known value, certified share, median and
    worst gap, shifted geometric mean time (s), median iterations.
    """
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["entry"], []).append(r)
    table = []
    for entry, rs in groups.items():
        gaps = np.array([float(r["gap"]) for r in rs])
        table.append({
            "entry": entry, "method": rs[0]["method"], "backend": rs[0]["backend"], "n": len(rs),
            "success": np.mean([r["status"] == "optimal" for r in rs]),
            "reached_best": np.mean(gaps <= REACHED),
            "median_gap": float(np.median(gaps)), "worst_gap": float(np.max(gaps)),
            "sgm_time_ms": 1e3 * shifted_geomean([float(r["solve_time_s"]) for r in rs]),
            "median_iterations": float(np.median([float(r["iterations"]) for r in rs])),
            "median_qp_iterations": float(np.median([float(r["qp_iterations"]) for r in rs])),
            "max_stationarity": float(np.max([float(r["stationarity"]) for r in rs if r["status"] == "optimal"]
                                             or [np.nan])),
        })
    return table


def summary_markdown(rows: list[dict], entries=None, skipped_rows=None) -> str:
    """``summary.md`` of a comparison: the summary table, reach by instance source, the skipped rows
    and the notes on how gaps and times are defined.
    """
    n_inst = len({r["instance"] for r in rows})
    lines = [f"# Solver comparison ({n_inst} instances)", "",
             "Gap to the best known value J* (the best of IPOPT from the given start, zero and 8 random "
             "starts, and of every method's feasible answer): `(J - J*) / max(1, J*)`; *reached* = gap <= 1e-6. "
             "Time: shifted geometric mean (shift 10 ms) of the wall time of the whole `relaxmpc.solve` call.", "",
             "| method | backend | success | reached best | median gap | worst gap | time [ms] (sgm) "
             "| median iterations | median QP iterations | max KKT residual |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for t in summary_table(rows):
        lines.append(f"| {t['method']} | {t['backend']} | {t['success']:.1%} | {t['reached_best']:.1%} "
                     f"| {t['median_gap']:.1e} | {t['worst_gap']:.2e} | {t['sgm_time_ms']:.2f} "
                     f"| {t['median_iterations']:.0f} | {t['median_qp_iterations']:.0f} "
                     f"| {t['max_stationarity']:.1e} |")
    sources = sorted({f"{r['source']} N={r['n_robots']}" for r in rows})
    lines += ["", "## Reached the best known value, by instance source", "",
              "| method | backend | " + " | ".join(sources) + " |", "|---|---|" + "---|" * len(sources)]
    for entry in dict.fromkeys(r["entry"] for r in rows):
        cells = []
        for source in sources:
            rs = [r for r in rows if r["entry"] == entry and f"{r['source']} N={r['n_robots']}" == source]
            cells.append(f"{np.mean([float(r['gap']) <= REACHED for r in rs]):.0%} ({len(rs)})" if rs else "")
        first = next(r for r in rows if r["entry"] == entry)
        lines.append(f"| {first['method']} | {first['backend']} | " + " | ".join(cells) + " |")
    if skipped_rows:
        lines += ["", f"## Skipped ({len(skipped_rows)})", "", "| instance | file | field | error |",
                  "|---|---|---|---|"]
        for s in skipped_rows:
            error = " ".join(str(s["error"]).split())[:160]
            lines.append(f"| {s['instance']} | {s['file']} | {s['field']} | {error} |")
    return "\n".join(lines) + "\n"


def plot_profile(rows: list[dict], path: Path) -> None:
    """Dolan-Moré profile: fraction of instances solved (status optimal) within tau times the
    fastest solve of that instance."""
    from . import plotting

    plt = plotting.plt
    labels = list(dict.fromkeys(f"{r['method']}:{r['backend']}" for r in rows))
    instances = list(dict.fromkeys(r["instance"] for r in rows))
    if not labels or not instances:
        return
    T = np.full((len(instances), len(labels)), np.inf)
    for r in rows:
        if r["status"] == "optimal":
            T[instances.index(r["instance"]), labels.index(f"{r['method']}:{r['backend']}")] = float(r["solve_time_s"])
    best = np.min(T, axis=1, keepdims=True)
    with np.errstate(invalid="ignore"):
        ratio = T / best
    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    taus = np.logspace(0, 3, 400)
    for j, label in enumerate(labels):
        ax.step(taus, [(ratio[:, j] <= t).mean() for t in taus], where="post", label=label, lw=1.2)
    ax.set_xscale("log")
    ax.set_xlabel("τ (solve time / fastest on the instance)")
    ax.set_ylabel("fraction of instances solved within τ")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7, loc="lower right")
    plotting.save_png(fig, path)


def plot_convergence(histories: dict, best: dict, path: Path) -> None:
    """J - J* against iteration for each method on the representative instances."""
    from . import plotting

    plt = plotting.plt
    names = sorted(histories)[:4]
    if not names:
        return
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.2), constrained_layout=True, squeeze=False)
    for ax, name in zip(axes[0], names):
        floor = best.get(name, 0.0)
        for h in histories[name].values():
            if h:
                floor = min(floor, min(h))
        for label, h in histories[name].items():
            if len(h) > 1:
                ax.semilogy(np.maximum(np.array(h) - floor, 1e-14) / max(1.0, floor), lw=1, label=label)
        ax.set_title(name)
        ax.set_xlabel("iteration")
    axes[0, 0].set_ylabel("(J - J*) / max(1, J*)")
    axes[0, -1].legend(fontsize=6)
    plotting.save_png(fig, path)
