"""The closest reproduction of the paper's Table II: the choices the paper leaves open, scanned
jointly, each variant scored by its largest relative error over the four published values
(distance 0.45 s / 42, centroid 1.05 s / 91 at v_lim = 5 m/s).

A variant is one value of every choice at once. The simulation choices (initial inputs, leader
gain, rate-limit reading, MPC input set) are shared by both strategies, as they would be in one
simulation study; the distance MPC's solve mode and the centroid MPC's target positions P* apply
to their strategy; the metric choices (threshold, convergence definition, energy definition) are
applied to the logged runs after the fact. Each value is labelled a defensible reading of the
paper's text or not, with the reason; a variant is defensible when all its values are.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..modelling.formation import Formation
from ..runs import Run, run_all

PAPER = {"distance_conv_time_s": 0.45, "distance_energy": 42.0, "centroid_conv_time_s": 1.05, "centroid_energy": 91.0}
WITHIN = 0.10  # the goal: every value within 10 %


@dataclass(frozen=True)
class Choice:
    """One value of an open choice: its label, whether it is a defensible reading of the paper's
    text, and why."""

    factor: str
    value: object
    label: str
    defensible: bool
    reason: str


def _c(factor, value, label, defensible, reason):
    return Choice(factor, value, label, defensible, reason)


INITIAL_INPUTS = (
    _c("initial inputs", "rest", "all at rest", True, "SPEC §4; 'initially placed along a horizontal line'"),
    _c("initial inputs", "leader", "leader already at 2 m/s", True, "'as the leader begins following it' may "
       "mean it is already on its way"),
    _c("initial inputs", "fleet", "whole fleet at 2 m/s", False, "nothing in the text sets the followers moving"),
)
LEADER_GAINS = tuple(_c("leader gain", g, f"k_p = {g:g} 1/s", True, "the tracking law is not given")
                     for g in (1.0, 2.0, 4.0))
RATE_READINGS = (
    _c("rate limit", 15.0, "|Δu| ≤ a_lim·Te = 0.75 m/s per step", True, "a_lim = 15 m/s² (Table I) per sample"),
    _c("rate limit", 300.0, "|Δu| ≤ 15 m/s per step", False, "the formula |Δu| ≤ a_lim read literally ignores "
       "the unit m/s² of Table I"),
)
INPUT_SETS = (
    _c("MPC input set", "box", "box constraints", True, "the text's intervals [-v_lim, v_lim], [-a_lim, a_lim]"),
)  # (norm constraints are not a reading of the text's intervals; their CVXPY route would dominate the scan time)
SOLVE_MODES = (
    _c("distance solve", "warm-start", "warm start alone", True, "one interior-point solve per sample"),
    _c("distance solve", "multi-start", "best of three starts", True, "the text names the interior-point "
       "algorithm, not its starting point"),
)
TARGETS = (
    _c("centroid P*", ("ahead", False), "P* ahead", True, "SPEC §4 (the Fig. 3 discussion)"),
    _c("centroid P*", ("ahead", True), "P* ahead, mirrored", True, "the text does not say which follower "
       "takes which side"),
    _c("centroid P*", ("behind", False), "P* behind", False, "contradicts the Fig. 3 discussion"),
    _c("centroid P*", ("behind", True), "P* behind, mirrored", False, "contradicts the Fig. 3 discussion"),
)
THRESHOLDS = tuple(_c("threshold", eps, f"ε = {eps:g} m", True, "not given") for eps in (0.02, 0.05, 0.1))
CONVERGENCE = (
    _c("convergence", "stay", "error stays below ε", True, "SPEC §5"),
    _c("convergence", "first", "error first below ε", True, "'formation conv time' may be the first entry"),
)
ENERGIES = (
    _c("energy", "norm", "Σ‖u‖ until convergence", True, "'the sum of all follower inputs until convergence'"),
    _c("energy", "abs", "Σ(|ux|+|uy|) until convergence", True, "the same sentence, inputs summed by component"),
    _c("energy", "norm_te", "Te·Σ‖u‖ until convergence", False, "a Te factor is not in the text"),
    _c("energy", "run", "Σ‖u‖ over the whole run", False, "the text says until convergence"),
)
SIMULATION = (INITIAL_INPUTS, LEADER_GAINS, RATE_READINGS, INPUT_SETS)
METRICS = (THRESHOLDS, CONVERGENCE, ENERGIES)
GROUPS = SIMULATION + (SOLVE_MODES, TARGETS) + METRICS  # the order of a variant's choices


def _targets(where: str, mirrored: bool) -> Formation:
    f = Formation.isosceles(ahead=(where == "ahead"))
    p = f.positions.copy()
    if mirrored:
        p[:, 1] = -p[:, 1]
    return Formation.from_positions(p)


def _scenario(init: Choice, gain: Choice, rate: Choice, input_set: Choice, mode: str = "warm-start",
              formation: Formation | None = None):
    from .scenarios import section_iv_scenario

    sc = section_iv_scenario(5.0)
    u0 = np.zeros((sc.n_robots, 2))
    v0 = sc.path.reference(0.0)[1]
    if init.value in ("leader", "fleet"):
        u0[0] = v0
    if init.value == "fleet":
        u0[1:] = v0
    changes = {"initial_inputs": u0, "leader_gain": gain.value, "a_lim": rate.value, "input_set": input_set.value,
               "solve_mode": mode}
    if formation is not None:
        changes["formation"] = formation
    return sc.with_(**changes)


def choices_of(labels) -> list[Choice]:
    """The choices of a variant from their labels (the ``choices`` column of ``paper_match.csv``,
    split at ``" | "``), one per group in :data:`GROUPS` order."""
    labels = labels.split(" | ") if isinstance(labels, str) else list(labels)
    if len(labels) != len(GROUPS):
        raise ValueError(f"a variant has {len(GROUPS)} choices, got {len(labels)}")
    out = []
    for group, label in zip(GROUPS, labels):
        match = [c for c in group if c.label == label]
        if not match:
            raise ValueError(f"unknown {group[0].factor} {label!r}")
        out.append(match[0])
    return out


def evaluate(labels, workers=None, progress=False, cache=None) -> dict:
    """The four Table II values of one variant (its two runs only)."""
    choices = choices_of(labels)
    sim, mode, target, metric = choices[:len(SIMULATION)], choices[len(SIMULATION)], \
        choices[len(SIMULATION) + 1], choices[len(SIMULATION) + 2:]
    runs = [Run(_scenario(*sim, mode=mode.value), "distance", keep_log=True),
            Run(_scenario(*sim, formation=_targets(*target.value)), "centroid", keep_log=True)]
    (_, dlog), (_, clog) = run_all(runs, workers, progress, desc="variant", cache=cache)
    return table2_values(measure(dlog, *(c.value for c in metric)), measure(clog, *(c.value for c in metric)))


def table2_values(distance: tuple, centroid: tuple) -> dict:
    """The four Table II values from the ``(time, energy)`` of each strategy."""
    return {"distance_conv_time_s": distance[0], "distance_energy": distance[1],
            "centroid_conv_time_s": centroid[0], "centroid_energy": centroid[1]}


def scan_runs() -> list[Run]:
    """Every distance run (simulation choices × solve mode) and centroid run (simulation
    choices × P*)."""
    runs = []
    for sim in itertools.product(*SIMULATION):
        tags = {"simulation": tuple(c.label for c in sim)}
        for mode in SOLVE_MODES:
            runs.append(Run(_scenario(*sim, mode=mode.value), "distance", keep_log=True,
                            tags={**tags, "choice": mode.label}))
        for target in TARGETS:
            runs.append(Run(_scenario(*sim, formation=_targets(*target.value)), "centroid", keep_log=True,
                            tags={**tags, "choice": target.label}))
    return runs


def measure(log, threshold: float, convergence: str, energy: str) -> tuple[float, float]:
    """``(convergence time, energy)`` of a logged run under one reading of the metrics."""
    error = np.asarray(log.error)
    if convergence == "stay":
        above = np.flatnonzero(error >= threshold)
        k = 0 if above.size == 0 else int(above[-1]) + 1
        k = None if k >= len(error) else k
    else:
        below = np.flatnonzero(error < threshold)
        k = int(below[0]) if below.size else None
    t = math.inf if k is None else float(log.times[k])
    u = np.asarray(log.inputs)[:, 1:]
    stop = len(u) if (k is None or energy == "run") else k
    if energy == "abs":
        e = float(np.sum(np.abs(u[:stop])))
    else:
        e = float(np.sum(np.linalg.norm(u[:stop], axis=-1)))
        if energy == "norm_te":
            e *= log.scenario.sample_time
    return t, e


def score(values: dict) -> float:
    """The largest relative error over the four Table II values."""
    return max(abs(values[k] / PAPER[k] - 1.0) if math.isfinite(values[k]) else math.inf for k in PAPER)


def paper_match(workers=None, progress=True, cache=None, best: int = 10) -> tuple[list[dict], dict]:
    """Rows of ``paper_match.csv`` (the SPEC default, then the best defensible variants, then the
    best of all) and a summary."""
    runs = scan_runs()
    outs = run_all(runs, workers, progress, desc="paper match", cache=cache)
    logs = {(r.strategy, r.tags["simulation"], r.tags["choice"]): log for r, (_, log) in zip(runs, outs)}
    metrics = list(itertools.product(*METRICS))
    measured = {(run_key, metric): measure(log, *(c.value for c in metric))  # each run once per reading
                for run_key, log in logs.items() for metric in metrics}
    variants = []
    for sim in itertools.product(*SIMULATION):
        key = tuple(c.label for c in sim)
        for mode, target, metric in itertools.product(SOLVE_MODES, TARGETS, metrics):
            values = table2_values(measured[(("distance", key, mode.label), metric)],
                                   measured[(("centroid", key, target.label), metric)])
            choices = list(sim) + [mode, target] + list(metric)
            variants.append({"choices": choices, **values, "max_relative_error": score(values),
                             "defensible": all(c.defensible for c in choices)})
    default = next(v for v in variants if [c.label for c in v["choices"]] == [
        INITIAL_INPUTS[0].label, LEADER_GAINS[1].label, RATE_READINGS[0].label, INPUT_SETS[0].label,
        SOLVE_MODES[0].label, TARGETS[0].label, THRESHOLDS[1].label, CONVERGENCE[0].label, ENERGIES[0].label])
    ranked = sorted(variants, key=lambda v: v["max_relative_error"])
    chosen = [("SPEC default", default)]
    chosen += [(f"defensible {i + 1}", v) for i, v in enumerate([v for v in ranked if v["defensible"]][:best])]
    chosen += [(f"any {i + 1}", v) for i, v in enumerate(ranked[:best])]
    rows = [_row(name, v) for name, v in chosen]
    best_defensible = next((v for v in ranked if v["defensible"]), None)
    summary = {"variants": len(variants), "runs": len(runs), "best": _row("any 1", ranked[0]),
               "best_defensible": _row("defensible 1", best_defensible), "default": _row("SPEC default", default),
               "within_goal": best_defensible is not None and best_defensible["max_relative_error"] <= WITHIN,
               "factor_effects": factor_effects(variants)}
    return rows, summary


def _row(name: str, v: dict) -> dict:
    reasons = [f"{c.label} ({'yes' if c.defensible else 'no'}: {c.reason})" for c in v["choices"]]
    return {"variant": name, "description": "; ".join(reasons), "choices": " | ".join(c.label for c in v["choices"]),
            **{k: v[k] for k in PAPER}, "max_relative_error": v["max_relative_error"],
            "defensible": "yes" if v["defensible"] else "no"}


def factor_effects(variants: list[dict]) -> list[dict]:
    """For every value of every choice, the best score of a defensible variant holding it (how much
    each reading can bring on its own, the others chosen jointly)."""
    out = []
    for i, group in enumerate(GROUPS):
        for choice in group:
            scores = [v["max_relative_error"] for v in variants
                      if v["choices"][i] is choice and all(c.defensible for j, c in enumerate(v["choices"]) if j != i)]
            out.append({"factor": choice.factor, "value": choice.label, "defensible": choice.defensible,
                        "best_score": min(scores) if scores else math.inf})
    return out


PAPER_MATCH_COLUMNS = ["variant", "description", "distance_conv_time_s", "distance_energy", "centroid_conv_time_s",
                       "centroid_energy", "max_relative_error", "defensible", "choices"]
