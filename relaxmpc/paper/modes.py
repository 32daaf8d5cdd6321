"""Table II by solve mode: the closed loop from its warm start alone (``warm-start``), from the
method's default starts at every sample (``multi-start``), and the multi-start run certified
sample by sample (``certified``): per sample the cheapest bound first, Shor-RLT (~0.1 s), then
relaxmpc's global method where Shor-RLT does not certify (:func:`relaxmpc.certify`, its exact bound,
warm-started from the loop's answer, :data:`GLOBAL_TIME_LIMIT` seconds), then with ``certify``
Gurobi's dual bound where both leave the sample open and Gurobi is installed; a sample is
certified when its best bound meets the rule for the loop's J
(:func:`relaxmpc.relaxations.result.certifies`: ``J - LB <= 1e-4 |J|`` or ``J - LB <= 1e-6``).

Every bound counted is computed by the run that counts it. They are recorded in
``table2_certificates.json`` beside the tables, one entry per (v_lim, sample) with the SHA-256 of the
problem's complete data; the record is written, never read back as proof. While a stage runs, each
finished bound is also kept in ``.cache/bounds`` beside the record, signed with this user's key
(:func:`relaxmpc.runs.store_signed`), so that a killed stage resumes with what it had finished;
``relaxmpc reproduce`` removes that folder when it is done.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from ..instances import problem_to_dict
from ..io import atomic_write_text, dumps, parse_json, read_text
from ..metrics import handedness_flips, max_input_change, orientation_flips
from ..relaxations import bound
from ..relaxations.along import logged_problem, logged_sample
from ..relaxations.result import CERTIFY_GAP as GAP  # relative gap certifying a sample's J
from ..runs import Run, load_signed, run_all, store_signed

MODES = ("warm-start", "multi-start", "certified")
V_LIMS = (5.0, 2.3)
CERTIFICATE_FORMAT = "relaxmpc-certificates/1"
CERTIFICATES = "table2_certificates.json"

TABLE2_MODES_COLUMNS = ["mode", "strategy", "v_lim", "conv_time_s", "energy", "final_error_m", "max_input_change",
                        "orientation_flips", "handedness_flips", "closed_loop_cost", "samples_certified",
                        "samples_total", "transient_samples", "transient_certified", "mean_solve_ms"]
SAMPLE_COLUMNS = ["v_lim", "k", "t", "transient", "objective", "shor_rlt_bound", "global_bound", "gurobi_bound",
                  "lower_bound", "certified_gap", "certified", "certified_by"]
STAGES = ("shor-rlt", "global", "gurobi")  # cheapest first; gurobi only with ``certify`` and when installed
GLOBAL_TIME_LIMIT = 10.0  # seconds per sample for the global methods


def mode_runs() -> list[Run]:
    """The closed-loop runs behind the table: the distance MPC in both solve modes, the centroid
    QP once per v_lim (convex: the modes coincide)."""
    from .scenarios import section_iv_scenario

    runs = []
    for v in V_LIMS:
        for mode in ("warm-start", "multi-start"):
            runs.append(Run(section_iv_scenario(v, solve_mode=mode), "distance", keep_log=True,
                            tags={"mode": mode}))
        runs.append(Run(section_iv_scenario(v), "centroid", keep_log=True, tags={"mode": "all"}))
    return runs


# ---------------------------------------------------------------------------- certificates
def load_certificates(path: Path) -> dict:
    """The stored bounds ``{key: entry}`` (empty when the file is absent; an invalid file is an
    error naming it)."""
    path = Path(path)
    if not path.exists():
        return {}
    data = parse_json(read_text(path, str(path)), str(path))
    if not isinstance(data, dict) or data.get("format") != CERTIFICATE_FORMAT or \
            not isinstance(data.get("entries"), dict):
        raise InvalidInputError(str(path), f"not a {CERTIFICATE_FORMAT} file")
    return data["entries"]


def save_certificates(path: Path, entries: dict) -> None:
    """Write the bound store atomically (entries sorted by key)."""
    atomic_write_text(path, dumps({"format": CERTIFICATE_FORMAT, "gap": GAP,
                                   "entries": dict(sorted(entries.items()))}, indent=1) + "\n")


def _bound_entry(problem, relaxation: str, answer=None) -> dict:
    if relaxation in ("global", "gurobi"):  # a global method, warm-started from the loop's answer
        from ..solvers import solve

        r = solve(problem, method=relaxation, time_limit=GLOBAL_TIME_LIMIT, initial_guess=answer)
        lb = float(r.stats.get("lower_bound", -math.inf))
        return {"lower_bound": lb if math.isfinite(lb) else None, "status": r.status,
                "certified": math.isfinite(lb), "time_s": r.solve_time, "solver_status": r.status,
                "exact": bool(r.stats.get("exact", False)), "nodes": int(r.stats.get("nodes", 0))}
    b = bound(problem, relaxation)
    return {"lower_bound": b.lower_bound if b.certified else None, "status": b.status,
            "certified": bool(b.certified), "time_s": b.solve_time,
            "solver_status": str(b.accuracy.get("solver_status", ""))}


def bound_sample(item: tuple) -> dict:
    """Worker: the requested relaxations' bounds on one logged sample's problem (``answer``: the
    loop's inputs there, the global methods' incumbent)."""
    data, relaxations, answer = item
    problem = logged_problem(data)
    return {name: _bound_entry(problem, name, answer) for name in relaxations}


def _key(v_lim: float, k: int) -> str:
    return f"{v_lim:g}/{k:03d}"


def certify_runs(logs: dict, path: Path, certify: bool = False, workers=None, progress=True,
                 stages: tuple = STAGES, only=None) -> list[dict]:
    """Per-sample rows of the multi-start distance runs ``logs`` (``{v_lim: log}``).

    Every bound a row counts is computed in this call, cheapest first, each stage on the samples
    the earlier ones leave uncertified: Shor-RLT, the global method (``global``,
    :data:`GLOBAL_TIME_LIMIT` s, from the loop's answer), and with ``certify`` Gurobi when installed
    (``stages`` selects among them). The store at ``path`` is a record of them, keyed by the sample
    and a hash of the problem's complete data (positions, inputs, formation, weights, limits,
    horizons, model): it is never evidence, so a stale or planted file changes no row. A bound above
    J certifies nothing (``certified_gap`` is then NaN); the gap is relative
    (:func:`relaxmpc.relaxations.result.relative_gap`). ``only``: a set of ``(v_lim, k)`` to keep."""
    from ..metrics import convergence_index
    from ..pool import run_parallel
    from ..relaxations.result import certifies, relative_gap
    from ..solvers import METHODS

    samples = []
    for v, log in logs.items():
        k_conv = convergence_index(log.error, log.scenario.epsilon)
        for k in range(len(log.inputs)):
            if only is not None and (v, k) not in only:
                continue
            data, problem, answer = logged_sample(log, k)
            entry = {"problem_sha256": problem_hash(problem), "bounds": {}}
            transient = k_conv is None or k < k_conv
            samples.append((v, k, data, entry, transient, float(log.solver[k]["objective"]), answer))

    resume = Path(path).parent / ".cache" / "bounds"  # signed, per problem: a killed stage resumes

    def cached(i, relaxation):
        return resume / f"{samples[i][3]['problem_sha256']}-{relaxation}.json"

    def run_jobs(todo, relaxation, desc):
        kept = []
        for i in todo:
            record = load_signed(cached(i, relaxation))
            if record is not None and record.get("problem_sha256") == samples[i][3]["problem_sha256"]:
                samples[i][3]["bounds"][relaxation] = record["bound"]
            else:
                kept.append(i)
        todo = kept
        if not todo:
            return
        resume.mkdir(parents=True, exist_ok=True)
        bar = None
        if progress and sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=desc, unit="bound")

        def keep(j, out):
            i = todo[j]
            samples[i][3]["bounds"].update(out)
            store_signed(cached(i, relaxation), {"problem_sha256": samples[i][3]["problem_sha256"],
                                                 "bound": out[relaxation]})
            if bar:
                bar.update()
        try:
            run_parallel(bound_sample, [(samples[i][2], (relaxation,), samples[i][6]) for i in todo],
                         workers or 1, keep)
        finally:
            if bar:
                bar.close()
        if progress and bar is None:
            print(f"{desc}: {len(todo)} samples", file=sys.stderr, flush=True)

    workers = workers or (os.cpu_count() or 1)
    done = []
    for stage in stages:
        if stage == "gurobi" and not (certify and "gurobi" in METHODS):
            continue
        todo = [i for i, s in enumerate(samples) if not certifies(s[5], _lb(s[3], done))]
        run_jobs(todo, stage, f"{stage} bounds")
        done.append(stage)
    save_certificates(path, {_key(v, k): entry for v, k, _, entry, *_ in samples})
    rows = []
    for v, k, data, entry, transient, J, _ in samples:
        lb = _lb(entry, done)
        gap = relative_gap(J, lb)
        by = next((stage for stage in done if certifies(J, _lb(entry, (stage,)))), "")
        rows.append({"v_lim": v, "k": k, "t": data[1], "transient": transient, "objective": J,
                     "shor_rlt_bound": _lb(entry, ("shor-rlt",)), "global_bound": _lb(entry, ("global",)),
                     "gurobi_bound": _lb(entry, ("gurobi",)), "lower_bound": lb, "certified_gap": gap,
                     "certified": certifies(J, lb), "certified_by": by})
    return rows


def problem_hash(problem) -> str:
    """SHA-256 of a problem's complete data (its instance dictionary, canonical JSON)."""
    import hashlib

    return hashlib.sha256(dumps(problem_to_dict(problem), sort_keys=True).encode()).hexdigest()


def _lb(entry: dict, names) -> float:
    """The best valid (certified) lower bound among ``names`` in an entry; -inf if none."""
    values = [entry["bounds"][n]["lower_bound"] for n in names
              if n in entry["bounds"] and entry["bounds"][n].get("certified") and
              entry["bounds"][n].get("lower_bound") is not None]
    return max(values) if values else -math.inf


# ---------------------------------------------------------------------------- the table
def _row(mode: str, log, metrics: dict) -> dict:
    return {"mode": mode, "strategy": log.strategy, "v_lim": log.scenario.v_lim,
            "conv_time_s": metrics["conv_time_s"], "energy": metrics["energy"],
            "final_error_m": metrics["final_error_m"], "max_input_change": max_input_change(log.inputs),
            "orientation_flips": orientation_flips(log), "handedness_flips": handedness_flips(log.positions),
            "closed_loop_cost": float(np.nansum([r["objective"] for r in log.solver])),
            "mean_solve_ms": 1e3 * metrics["mean_solve_time_s"]}


def table2_modes(out: Path, workers=None, progress=True, cache: Path | None = None, certify: bool = False,
                 certificates: Path | None = None, stages: tuple = STAGES) -> tuple[list[dict], list[dict]]:
    """Rows of ``table2_modes.csv`` and of ``table2_certificates.csv``; ``certificates`` is the
    bound store (default ``out/table2_certificates.json``); ``certify`` adds Gurobi's stage,
    ``stages`` selects the stages (:func:`certify_runs`)."""
    runs = mode_runs()
    outs = run_all(runs, workers, progress, desc="table II modes", cache=cache)
    rows, multi = [], {}
    for run, (metrics, log) in zip(runs, outs):
        if run.strategy == "centroid":
            # one run for the three modes: a convex QP solved to optimality is globally optimal
            row, k_conv = _row("", log, metrics), _k_conv(log)
            rows += [{**row, "mode": mode} for mode in MODES[:2]]
            rows.append({**row, "mode": "certified",
                         "samples_certified": sum(r["status"] == "optimal" for r in log.solver),
                         "samples_total": len(log.solver), "transient_samples": k_conv,
                         "transient_certified": sum(r["status"] == "optimal" for r in log.solver[:k_conv])})
            continue
        rows.append(_row(run.tags["mode"], log, metrics))
        if run.tags["mode"] == "multi-start":
            multi[run.scenario.v_lim] = (log, metrics)
    store = Path(certificates) if certificates is not None else Path(out) / CERTIFICATES
    samples = certify_runs({v: log for v, (log, _) in multi.items()}, store, certify, workers, progress, stages)
    for v, (log, metrics) in multi.items():
        mine = [s for s in samples if s["v_lim"] == v]
        transient = [s for s in mine if s["transient"]]
        rows.append({**_row("certified", log, metrics), "samples_certified": sum(s["certified"] for s in mine),
                     "samples_total": len(mine), "transient_samples": len(transient),
                     "transient_certified": sum(s["certified"] for s in transient)})
    order = {(m, s, v): i for i, (m, s, v) in enumerate(
        (m, s, v) for s in ("distance", "centroid") for v in V_LIMS for m in MODES)}
    rows.sort(key=lambda r: order[(r["mode"], r["strategy"], r["v_lim"])])
    return rows, samples


def _k_conv(log) -> int:
    from ..metrics import convergence_index

    k = convergence_index(log.error, log.scenario.epsilon)
    return len(log.solver) if k is None else k
