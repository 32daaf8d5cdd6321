"""The paper's perspectives (Section V) and its unsimulated Table III formalism as experiments:
orientation regulation, offset-free MPC under drifts, unicycle followers, the absolute-position
strategy and imperfect communication, and the distributed MPC (:mod:`relaxmpc.paper.distributed`).
``relaxmpc reproduce`` writes them to ``DIR/extensions/``.

Written as a researcher extending the toolkit would, through the public API only (a test checks
that no private name is used and nothing is patched): cost terms and constraints added to a
:class:`relaxmpc.sim.Scenario`, plants, estimators and leader predictors from
:mod:`relaxmpc.sim`, the unicycle model, and :class:`relaxmpc.runs.Run` on the process pool.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

import relaxmpc as rm
from relaxmpc import metrics, plotting
from relaxmpc.runs import Run, run_all

ORIENTATION_COLUMNS = ["strategy", "variant", "v_lim", "conv_time_s", "energy", "final_error_m",
                       "orientation_error_deg", "cone_held_fraction"]
INTEGRAL_COLUMNS = ["path", "strategy", "controller", "disturbance", "level", "static_error_m"]
UNICYCLE_COLUMNS = ["controller", "method", "omega_max", "conv_time_s", "energy", "final_error_m",
                    "max_abs_omega"]
ABSOLUTE_COLUMNS = ["strategy", "v_lim", "conv_time_s", "energy", "final_error_m", "orientation_error_deg",
                    "orientation_range_deg", "shape_error", "scale_error", "centroid_spread_m"]
COMMUNICATION_COLUMNS = ["strategy", "delay_samples", "loss_probability", "conv_time_s", "final_error_m"]
# columns that depend on timing or on nothing deterministic: none (every column above is checked)

BEARING_WEIGHT = 2.0  # the orientation cost term's weight (J's distance term has weight q = 1)
CONE_LADDER = (10.0, 30.0, 60.0, 89.0)  # degrees: the constraint variant's cones, tightest first
CONE_HALF_ANGLE = CONE_LADDER[0]
DRIFT_LEVELS = (0.1, 0.2, 0.4)  # m/s: the largest follower drift of each disturbance level
LEADER_BIAS = 0.2  # m/s: the constant error of the leader's predicted inputs
STATIC_WINDOW = 2.0  # s: static error = mean formation error over the last seconds
OMEGA_MAX = (1.0, 2.0, 4.0)  # rad/s
DELAYS = (0, 1, 2, 4)
LOSSES = (0.0, 0.1, 0.3)
SOLVE_MODE = "warm-start"  # the Section IV runs' mode, so that each baseline row is Table II's


def scenario(**changes):
    """The paper scenario (SPEC defaults) in the Section IV runs' solve mode, with ``changes``."""
    return rm.paper_scenario(**{"solve_mode": SOLVE_MODE, **changes})


def _formation() -> rm.Formation:
    return scenario().formation


def leader_bearings(formation: rm.Formation) -> np.ndarray:
    """Unit vectors from the leader to followers 1 and 2 in the desired formation (frame R)."""
    p = formation.positions
    x = p[1:3] - p[0]
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def tightest_cone(problem, **options):
    """The constraint variant's solve: bearing cones on the two leader edges at the end of the
    horizon, the tightest of ``CONE_LADDER`` that the MPC can meet from the current state, else
    none. (A cone at every step cannot be met in the transient: the followers start on the wrong
    side of the leader and cannot reach it within a sample or the 1 s horizon; SCP and IPOPT both
    report such a problem locally infeasible.)"""
    bearings = leader_bearings(_formation())
    base = tuple(c for c in problem.extra_constraints if not isinstance(c, rm.BearingCone))
    for angle in CONE_LADDER:
        cone = rm.BearingCone(edges=((0, 1), (0, 2)), bearings=bearings, half_angle_deg=angle,
                              steps=(problem.prediction_horizon,))
        result = rm.solve(problem.replace(extra_constraints=base + (cone,)), **options)
        if result.status == "optimal":
            return result
    return rm.solve(problem.replace(extra_constraints=base), **options)


def _cone_held(log, bearings: np.ndarray, half_angle_deg: float) -> float:
    """Share of the samples after convergence at which both leader edges lie in their cones."""
    k = metrics.convergence_index(log.error, log.scenario.epsilon) or 0
    c, s = np.cos(log.headings[k:]), np.sin(log.headings[k:])
    rel = log.positions[k:len(log.headings), 1:3] - log.positions[k:len(log.headings), :1]
    frame_r = np.stack([c[:, None] * rel[..., 0] + s[:, None] * rel[..., 1],
                        -s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]], axis=-1)
    unit = frame_r / np.linalg.norm(frame_r, axis=-1, keepdims=True)
    angles = np.degrees(np.arccos(np.clip(np.sum(unit * bearings[None], axis=-1), -1.0, 1.0)))
    return float(np.mean(np.all(angles <= half_angle_deg + 1e-6, axis=1))) if len(angles) else math.nan


# ---------------------------------------------------------------------------- the runs
def orientation_runs() -> list[Run]:
    """Distance MPC without orientation regulation, with the bearing cost term, with bearing
    cones (:func:`tightest_cone`), and the centroid MPC for reference, at v_lim 5 and 2.3."""
    f = _formation()
    term = rm.BearingTracking.from_formation(f, weight=BEARING_WEIGHT)
    cone = rm.BearingCone(edges=((0, 1), (0, 2)), bearings=leader_bearings(f), half_angle_deg=CONE_HALF_ANGLE,
                          steps=(scenario().prediction_horizon,))
    runs = []
    for v in (5.0, 2.3):
        base = scenario(v_lim=v)
        tags = {"experiment": "orientation", "v_lim": v}
        runs += [Run(base, "distance", keep_log=True, tags={**tags, "strategy": "distance", "variant": "none"}),
                 Run(base.with_(extra_costs=(term,)), "distance", keep_log=True,
                     tags={**tags, "strategy": "distance", "variant": "cost"}),
                 Run(base.with_(extra_constraints=(cone,)), "distance", keep_log=True, solve_fn=tightest_cone,
                     tags={**tags, "strategy": "distance", "variant": "constraint"}),
                 Run(base, "centroid", keep_log=True, tags={**tags, "strategy": "centroid", "variant": "none"})]
    return runs


def drifts(level: float, n_robots: int = 3) -> rm.sim.ConstantDrift:
    """Heterogeneous constant drifts: follower i drifts at ``level (1 - 0.4 (i - 1))`` m/s in its
    own direction (a uniform drift would cancel in the relative positions); the leader none."""
    velocities = [[0.0, 0.0]]
    for i in range(1, n_robots):
        angle = 2.0 * np.pi * i / n_robots + 0.5
        velocities.append([level * (1 - 0.4 * (i - 1)) * np.cos(angle), level * (1 - 0.4 * (i - 1)) * np.sin(angle)])
    return rm.sim.ConstantDrift(velocities=velocities)


def integral_runs() -> list[Run]:
    """Both strategies, plain and offset-free (a drift estimate fed into the prediction), under
    no disturbance, three drift levels and a biased leader prediction, on a straight path (a
    truly static steady state) and on the paper's sine path."""
    runs = []
    for path_name, path in (("straight", rm.sim.StraightPath()), ("sine", rm.sim.SinePath())):
        base = scenario(path=path)
        cases = [("none", 0.0, base)]
        cases += [("drift", d, base.with_(plant=rm.sim.SingleIntegratorPlant(disturbance=drifts(d))))
                  for d in DRIFT_LEVELS]
        biased = rm.sim.BiasedLeaderPredictor(rm.sim.LeaderTracker(path, base.leader_gain),
                                              offset=(LEADER_BIAS, -LEADER_BIAS / 2))
        cases.append(("leader-bias", LEADER_BIAS, base.with_(leader_predictor=biased)))
        for kind, level, sc in cases:
            for strategy in ("distance", "centroid"):
                for controller, estimator in (("plain", None), ("offset-free", rm.sim.DriftEstimator(gain=0.5))):
                    runs.append(Run(sc.with_(estimator=estimator), strategy, keep_log=True,
                                    tags={"experiment": "integral", "path": path_name, "strategy": strategy,
                                          "controller": controller, "disturbance": kind, "level": level}))
    return runs


def unicycle_runs(include_ipopt: bool = True) -> list[Run]:
    """Unicycle followers at each ω_max: the holonomic MPC driving look-ahead points, and the MPC
    on the unicycle model (SCP, and IPOPT for reference)."""
    runs = []
    for omega in OMEGA_MAX:
        model = rm.Unicycle(v_max=5.0, omega_max=omega, a_max=15.0, alpha_max=30.0)
        tags = {"experiment": "unicycle", "omega_max": omega}
        lookahead = scenario(plant=rm.sim.LookaheadUnicyclePlant(model=model),
                                      initial_headings=(0.0, 0.0, 0.0))
        runs.append(Run(lookahead, "distance", keep_log=True,
                        tags={**tags, "controller": "holonomic-lookahead", "method": "scp"}))
        mpc = scenario(model=model, input_limits=model.input_limits(0.05),
                                plant=rm.sim.UnicyclePlant(model=model), initial_headings=(0.0, 0.0, 0.0))
        runs.append(Run(mpc, "distance", keep_log=True, tags={**tags, "controller": "unicycle-mpc", "method": "scp"}))
        if include_ipopt and "ipopt" in rm.METHODS:
            runs.append(Run(mpc, "distance", keep_log=True, method="ipopt",
                            tags={**tags, "controller": "unicycle-mpc", "method": "ipopt"}))
    return runs


def absolute_runs() -> list[Run]:
    """The three formalisms of Table III at v_lim 5 and 2.3."""
    return [Run(scenario(v_lim=v), s, keep_log=True, tags={"experiment": "absolute", "strategy": s,
                                                                     "v_lim": v})
            for v in (5.0, 2.3) for s in ("absolute", "centroid", "distance")]


def communication_runs() -> list[Run]:
    """Both strategies with measurements ``d`` samples late and follower input packets lost with
    probability p (a lost packet holds the previous input; seeded)."""
    runs = []
    for strategy in ("distance", "centroid"):
        for d in DELAYS:
            for p in LOSSES:
                plant = rm.sim.LossyChannel(loss_probability=p, seed=7) if p > 0 else None
                estimator = rm.sim.DelayedMeasurement(delay=d) if d > 0 else None
                sc = scenario(plant=plant, estimator=estimator)
                runs.append(Run(sc, strategy, keep_log=True,
                                tags={"experiment": "communication", "strategy": strategy, "delay_samples": d,
                                      "loss_probability": p}))
    return runs


# ---------------------------------------------------------------------------- the rows
def _static_error(log) -> float:
    last = log.times >= log.times[-1] - STATIC_WINDOW
    return float(np.mean(log.error[last]))


def _row(run: Run, m: dict, log, columns: list[str]) -> dict:
    values = {**run.tags, **m}
    if "orientation_error_deg" in columns:
        values["orientation_error_deg"] = metrics.orientation_error_deg(log)
    return {c: values.get(c, math.nan) for c in columns}


def experiment_rows(runs: list[Run], outs: list) -> dict:
    """The five tables from finished runs: ``{name: rows}``."""
    tables: dict = {k: [] for k in ("orientation", "integral_action", "unicycle", "absolute", "communication")}
    f = _formation()
    bearings = leader_bearings(f)
    for run, (m, log) in zip(runs, outs):
        kind = run.tags["experiment"]
        if kind == "orientation":
            row = _row(run, m, log, ORIENTATION_COLUMNS)
            row["cone_held_fraction"] = _cone_held(log, bearings, CONE_HALF_ANGLE)
            tables["orientation"].append(row)
        elif kind == "integral":
            tables["integral_action"].append({**{c: run.tags.get(c) for c in INTEGRAL_COLUMNS},
                                              "static_error_m": _static_error(log)})
        elif kind == "unicycle":
            row = _row(run, m, log, UNICYCLE_COLUMNS)
            row["max_abs_omega"] = float(np.max(np.abs(log.inputs[:, 1:, 1]))) \
                if run.tags["controller"] == "unicycle-mpc" else math.nan
            tables["unicycle"].append(row)
        elif kind == "absolute":
            row = _row(run, m, log, ABSOLUTE_COLUMNS)
            row.update(metrics.shape_measures(log))
            tables["absolute"].append(row)
        else:
            tables["communication"].append(_row(run, m, log, COMMUNICATION_COLUMNS))
    return tables


def all_runs() -> list[Run]:
    """Every closed-loop run of the extension experiments, in table order."""
    return orientation_runs() + integral_runs() + unicycle_runs() + absolute_runs() + communication_runs()


# ---------------------------------------------------------------------------- claims
def claims(tables: dict) -> dict:
    """The issue's acceptance claims, evaluated on the tables."""
    o = {(r["strategy"], r["variant"], r["v_lim"]): r for r in tables["orientation"]}
    out = {}
    for variant in ("cost", "constraint"):
        ratios = [o[("distance", variant, v)]["orientation_error_deg"]
                  / o[("distance", "none", v)]["orientation_error_deg"]
                  for v in (5.0, 2.3)]
        out[f"orientation_{variant}_ratio"] = max(ratios)
        out[f"orientation_{variant}_holds"] = max(ratios) <= 0.2
    d23 = o[("distance", "cost", 2.3)]["conv_time_s"]
    c23 = o[("centroid", "none", 2.3)]["conv_time_s"]
    out["regulated_keeps_2.3_advantage"] = math.isfinite(d23) and (not math.isfinite(c23) or c23 > d23)
    ia = {(r["path"], r["strategy"], r["controller"], r["disturbance"], r["level"]): r["static_error_m"]
          for r in tables["integral_action"]}
    ratios = []
    for (path, strategy, controller, kind, level), plain in ia.items():
        if path == "straight" and controller == "plain" and kind != "none" and plain > 1e-3:
            ratios.append(ia[(path, strategy, "offset-free", kind, level)] / plain)
    out["offset_free_worst_ratio"] = max(ratios) if ratios else math.nan
    out["offset_free_holds"] = bool(ratios) and max(ratios) <= 0.1
    uni = [r for r in tables["unicycle"] if r["controller"] == "unicycle-mpc" and r["method"] == "scp"]
    out["unicycle_mpc_converges_everywhere"] = all(math.isfinite(r["conv_time_s"]) for r in uni)
    return out


# ---------------------------------------------------------------------------- output
def _csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    from relaxmpc.results import write_table

    write_table(path, rows, columns, digits=6)


def figures(out: Path, runs: list[Run], outs: list) -> None:
    """Write the extension figures (orientation, offset-free, unicycle, absolute, communication) into
    ``out``, as PNG and PDF.
    """
    logs = {tuple(sorted(r.tags.items())): log for r, (_, log) in zip(runs, outs)}

    def get(**tags):
        return next(log for key, log in logs.items() if all((k, v) in key for k, v in tags.items()))

    plotting.save(plotting.trajectories_figure(
        [get(experiment="orientation", variant=v, strategy="distance", v_lim=5.0)
         for v in ("none", "cost", "constraint")],
        ["distance, no orientation regulation", f"with the bearing term (weight {BEARING_WEIGHT:g})",
         f"with {CONE_HALF_ANGLE:g} deg bearing cones"]), out / "orientation")
    fig, axes = plotting.plt.subplots(1, 2, figsize=(10.4, 3.0), constrained_layout=True)
    for ax, strategy in zip(axes, ("distance", "centroid")):
        pairs = [(get(experiment="integral", path="straight", strategy=strategy, controller=c, disturbance=d,
                      level=lv), f"{c}, {d} {lv:g}")
                 for d, lv in (("drift", 0.2), ("leader-bias", LEADER_BIAS)) for c in ("plain", "offset-free")]
        plotting.error_figure([p[0] for p in pairs], [p[1] for p in pairs], title=f"{strategy}, straight path", ax=ax)
    plotting.save(fig, out / "integral_action")
    plotting.save(plotting.trajectories_figure(
        [get(experiment="unicycle", controller=c, method="scp", omega_max=2.0)
         for c in ("holonomic-lookahead", "unicycle-mpc")],
        ["unicycles, holonomic MPC on look-ahead points (omega_max 2)", "unicycles, MPC on the unicycle model"]),
        out / "unicycle")
    plotting.save(plotting.trajectories_figure(
        [get(experiment="absolute", strategy=s, v_lim=5.0) for s in ("absolute", "centroid", "distance")],
        ["absolute positions", "centroid position", "distances"]), out / "absolute")
    fig, axes = plotting.plt.subplots(1, 2, figsize=(10.4, 3.0), constrained_layout=True)
    for ax, strategy in zip(axes, ("distance", "centroid")):
        cases = [(0, 0.0), (2, 0.0), (4, 0.0), (0, 0.3), (4, 0.3)]
        plotting.error_figure([get(experiment="communication", strategy=strategy, delay_samples=d, loss_probability=p)
                               for d, p in cases], [f"delay {d}, loss {p:g}" for d, p in cases],
                              title=f"{strategy}: delayed measurements, lost packets", ax=ax)
    plotting.save(fig, out / "communication")


def _fmt(v, digits=3):
    if isinstance(v, float):
        return "not converged" if math.isinf(v) else f"{v:.{digits}f}"
    return str(v)


def readme(tables: dict, verdict: dict) -> str:
    """``extensions/README.md``: each claim, whether it holds, and what the numbers mean."""
    o = {(r["strategy"], r["variant"], r["v_lim"]): r for r in tables["orientation"]}
    lines = ["# The paper's perspectives as experiments", "",
             "Generated by `relaxmpc reproduce` (`relaxmpc/paper/extensions.py`, public API only). Scenario: the "
             "paper's (SPEC defaults) unless a row says otherwise; metrics as in Table II (SPEC §5).", "",
             "## Orientation regulation (`orientation.csv`, `orientation.png`)", "",
             "| strategy | variant | v_lim | conv. time [s] | energy | final error [m] | orientation error [deg] "
             "| cones held |", "|---|---|---|---|---|---|---|---|"]
    for r in tables["orientation"]:
        lines.append(f"| {r['strategy']} | {r['variant']} | {r['v_lim']:g} | {_fmt(r['conv_time_s'], 2)} | "
                     f"{_fmt(r['energy'], 1)} | {_fmt(r['final_error_m'], 4)} | {_fmt(r['orientation_error_deg'], 1)} "
                     f"| {_fmt(r['cone_held_fraction'], 2)} |")
    lines += ["", f"- Claim: regulated orientation error ≤ 0.2× the unregulated one at both speeds. Bearing term: "
              f"**{'holds' if verdict['orientation_cost_holds'] else 'fails'}** (worst ratio "
              f"{verdict['orientation_cost_ratio']:.3f}); bearing cones: "
              f"**{'holds' if verdict['orientation_constraint_holds'] else 'fails'}** (worst ratio "
              f"{verdict['orientation_constraint_ratio']:.3f}).",
              f"- Claim: with regulation the distance strategy keeps its advantage at 2.3 m/s (it converges where "
              "the centroid strategy does not, or sooner): "
              f"**{'holds' if verdict['regulated_keeps_2.3_advantage'] else 'fails'}** "
              f"(distance + bearing term {_fmt(o[('distance', 'cost', 2.3)]['conv_time_s'], 2)} s, centroid "
              f"{_fmt(o[('centroid', 'none', 2.3)]['conv_time_s'], 2)} s).",
              "- The price: regulating the orientation makes the followers travel round the leader to their "
              "side of it, so convergence takes longer and costs more energy than the free-orientation distance "
              "MPC, which lets the formation settle at whatever rotation is nearest (Fig. 2a's \"seemingly "
              "arbitrary trajectories\").",
              "- Cones at every prediction step cannot be met from the paper's initial positions (the followers "
              "start on the wrong side of the leader and cannot reach the cones within a sample or the 1 s "
              "horizon: SCP and IPOPT both report that MPC locally infeasible). The constraint variant therefore "
              "puts the cones on the horizon's last step and takes the tightest of "
              f"{', '.join(f'{a:g}' for a in CONE_LADDER)} "
              "degrees that can be met from the current state (`tightest_cone`); `cones held` is the share of "
              f"samples after convergence at which both leader edges lie within {CONE_HALF_ANGLE:g} degrees. The "
              "formation then converges in shape first and turns into its orientation afterwards, so the largest "
              "orientation error after convergence stays well above the cost term's: a different trade-off, not "
              "the 0.2x the cost term reaches (at 5 m/s: "
              f"{_fmt(o[('distance', 'constraint', 5.0)]['conv_time_s'], 2)} s and energy "
              f"{_fmt(o[('distance', 'constraint', 5.0)]['energy'], 1)} against "
              f"{_fmt(o[('distance', 'none', 5.0)]['conv_time_s'], 2)} s and "
              f"{_fmt(o[('distance', 'none', 5.0)]['energy'], 1)} without regulation; at 2.3 m/s "
              f"{_fmt(o[('distance', 'constraint', 2.3)]['conv_time_s'], 2)} s).", "",
              "## Offset-free MPC (`integral_action.csv`, `integral_action.png`)", "",
              "Disturbances: heterogeneous constant follower drifts (follower i at `level (1 - 0.4 (i - 1))` m/s, "
              "each in its own direction) and a leader prediction biased by a constant input error; `offset-free` "
              "feeds a drift estimate from measured against predicted motion into the prediction "
              "(`relaxmpc.sim.DriftEstimator`, a disturbance model, not an integral state). Static error = mean "
              f"formation error over the last {STATIC_WINDOW:g} s.", "",
              "| path | strategy | disturbance | level | plain [m] | offset-free [m] | ratio |",
              "|---|---|---|---|---|---|---|"]
    ia = {(r["path"], r["strategy"], r["controller"], r["disturbance"], r["level"]): r["static_error_m"]
          for r in tables["integral_action"]}
    for (path, strategy, controller, kind, level), plain in ia.items():
        if controller != "plain":
            continue
        free = ia[(path, strategy, "offset-free", kind, level)]
        lines.append(f"| {path} | {strategy} | {kind} | {level:g} | {plain:.5f} | {free:.5f} | "
                     f"{free / plain if plain > 0 else math.nan:.3f} |")
    lines += ["", f"- Claim: offset-free ≤ 0.1× the plain static error wherever plain shows one (straight path, "
              f"plain error above 1 mm): **{'holds' if verdict['offset_free_holds'] else 'fails'}** (worst ratio "
              f"{verdict['offset_free_worst_ratio']:.4f}).",
              "- On the sine path the undisturbed MPC already has an error in the bends (the `none` rows), which no "
              "disturbance model removes: there the offset-free controller brings each disturbed run back to the "
              "undisturbed level, so the ratio to plain is bounded by that level, not by the disturbance.", "",
              "## Unicycle followers (`unicycle.csv`, `unicycle.png`)", "",
              "| controller | method | omega_max [rad/s] | conv. time [s] | energy | final error [m] | max abs omega |",
              "|---|---|---|---|---|---|---|"]
    for r in tables["unicycle"]:
        lines.append(f"| {r['controller']} | {r['method']} | {r['omega_max']:g} | {_fmt(r['conv_time_s'], 2)} | "
                     f"{_fmt(r['energy'], 1)} | {_fmt(r['final_error_m'], 4)} | {_fmt(r['max_abs_omega'], 2)} |")
    lines += ["", f"- Claim: the unicycle MPC (SCP) converges at every omega_max tried: "
              f"**{'holds' if verdict['unicycle_mpc_converges_everywhere'] else 'fails'}**. The holonomic MPC on "
              "look-ahead points regulates the look-ahead points, not the robots' bodies; the unicycle MPC "
              "predicts the headings and respects omega_max in the prediction (energy: the sum of |v|). SCP and "
              "IPOPT, each from its own warm starts, can settle in different local minima of an early sample, "
              "after which their closed loops part: the rows compare controllers, not solvers.", "",
              "## The absolute-position formalism (`absolute.csv`, `absolute.png`)", "",
              "| strategy | v_lim | conv. time [s] | energy | final error [m] | orientation error [deg] "
              "| orientation range [deg] | shape error | scale error | centroid spread [m] |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in tables["absolute"]:
        lines.append(f"| {r['strategy']} | {r['v_lim']:g} | {_fmt(r['conv_time_s'], 2)} | {_fmt(r['energy'], 1)} | "
                     f"{_fmt(r['final_error_m'], 4)} | {_fmt(r['orientation_error_deg'], 1)} | "
                     f"{_fmt(r['orientation_range_deg'], 1)} | {_fmt(r['shape_error'], 4)} | "
                     f"{_fmt(r['scale_error'], 4)} | {_fmt(r['centroid_spread_m'], 3)} |")
    lines += ["", "- Table III's measured columns for the three formalisms: absolute and centroid positions fix the "
              "orientation in frame R (small orientation error and range); distances leave it free.", "",
              "## Imperfect communication (`communication.csv`, `communication.png`)", "",
              "| strategy | delay [samples] | loss probability | conv. time [s] | final error [m] |",
              "|---|---|---|---|---|"]
    for r in tables["communication"]:
        lines.append(f"| {r['strategy']} | {r['delay_samples']} | {r['loss_probability']:g} | "
                     f"{_fmt(r['conv_time_s'], 2)} | {_fmt(r['final_error_m'], 4)} |")
    lines += ["", "- Measurements `d` samples late make the MPC start from where the fleet was; lost packets hold "
              "a follower's previous input (seeded, so the rows are reproducible)."]
    return "\n".join(lines) + "\n"


def run_extensions(out: Path, workers: int | None = None, progress: bool = True, cache: Path | None = None) -> dict:
    """Run every experiment (one pool), write the five CSVs, figures and README into ``out``;
    returns ``{"tables": ..., "claims": ...}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = all_runs()
    outs = run_all(runs, workers, progress, desc="extensions", cache=cache)
    tables = experiment_rows(runs, outs)
    for name, columns in (("orientation", ORIENTATION_COLUMNS), ("integral_action", INTEGRAL_COLUMNS),
                          ("unicycle", UNICYCLE_COLUMNS), ("absolute", ABSOLUTE_COLUMNS),
                          ("communication", COMMUNICATION_COLUMNS)):
        _csv(out / f"{name}.csv", tables[name], columns)
    figures(out, runs, outs)
    verdict = claims(tables)
    text = readme(tables, verdict)
    from .distributed import run_distributed

    distributed = run_distributed(out, workers, progress, cache)
    text += "\n" + distributed["readme"]
    skipped = "; ".join(s for s in (skipped_rows(), distributed["skipped"]) if s)
    if skipped:
        import sys

        print(f"reproduce: {skipped}", file=sys.stderr, flush=True)
        text += f"\n**Skipped in this run:** {skipped}\n"
    from ..io import atomic_write_text

    atomic_write_text(out / "README.md", text)
    return {"tables": tables, "claims": verdict, "skipped": skipped, "distributed": distributed}


def skipped_rows() -> str:
    """Why rows of the committed tables are left out of this run ('' when none is)."""
    import relaxmpc as rm

    if "ipopt" in rm.METHODS:
        return ""
    return ("the IPOPT rows of unicycle.csv, because CasADi is not installed "
            "(pip install -e \".[ipopt]\" adds it)")
