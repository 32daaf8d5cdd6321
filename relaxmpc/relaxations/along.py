"""Lower bounds along a closed-loop run: the problems a logged run solved, bounded by a
relaxation, beside the objective the loop's solver reached."""

from __future__ import annotations

import numpy as np

from ..sim.loop import mpc_problem
from . import RELAXATIONS, bound


def sample_data(log, k: int) -> tuple:
    """``(scenario, t, positions, previous_inputs, warm-start plan)`` of sample ``k`` of a logged
    run (world frame): what :func:`logged_problem` needs, picklable for worker processes."""
    sc = log.scenario
    if k:
        previous = log.inputs[k - 1]
    else:
        previous = np.zeros_like(log.inputs[0]) if sc.initial_inputs is None else np.asarray(sc.initial_inputs)
    plan = None if k == 0 else np.concatenate([log.plans[k - 1][1:], log.plans[k - 1][-1:]])
    return sc, k * sc.sample_time, np.asarray(log.positions[k]), np.asarray(previous), plan


def logged_problem(data: tuple, strategy: str = "distance"):
    """The MPC problem a perfectly measured closed loop solved at a sample (:func:`sample_data`)."""
    sc, t, positions, previous, plan = data
    problem, _ = mpc_problem(sc, strategy, t, positions, previous, plan)
    return problem


def logged_sample(log, k: int, strategy: str = "distance") -> tuple:
    """``(data, problem, answer)`` of sample ``k``: its :func:`sample_data`, the problem
    :func:`logged_problem` poses from it (in frame R), and the loop's answer there in that frame
    (its plan is stored in the world frame), e.g. a global method's incumbent."""
    data = sample_data(log, k)
    sc, t, positions, previous, plan = data
    problem, rotation = mpc_problem(sc, strategy, t, positions, previous, plan)
    return data, problem, np.asarray(log.plans[k]) @ rotation  # u_world = u_R @ rotation.T


def bounds_along(log, every: int = 10, relaxation: str = "shor-rlt", solver: str = "clarabel") -> list[dict]:
    """Rows ``(k, t, objective, lower_bound, certified, certified_gap, bound_time_s)`` at every
    ``every``-th sample of a distance-strategy run with perfect measurements."""
    rows = []
    sc = log.scenario
    for k in range(0, len(log.inputs), every):
        problem = logged_problem(sample_data(log, k))
        name = relaxation if problem.input_set in RELAXATIONS[relaxation].capabilities.input_sets else "shor"
        b = bound(problem, name, solver)
        objective = log.solver[k]["objective"] if log.strategy == "distance" else np.nan
        rows.append({"k": k, "t": k * sc.sample_time, "objective": objective, "lower_bound": b.lower_bound,
                     "certified": b.certified, "certified_gap": b.certified_gap(objective)
                     if np.isfinite(objective) else np.nan, "bound_time_s": b.solve_time})
    return rows


def bounds_figure(rows: list[dict], title: str = ""):
    """J and the lower bound against time (log scale)."""
    from ..studies import plotting

    plt = plotting.plt
    fig, ax = plt.subplots(figsize=(6.2, 3.4), constrained_layout=True)
    t = [r["t"] for r in rows]
    ax.semilogy(t, [max(r["objective"], 1e-12) for r in rows], "o-", color="tab:blue", ms=3,
                label="J (SCP, closed loop)")
    ax.semilogy(t, [max(r["lower_bound"], 1e-12) for r in rows], "s--", color="tab:green", ms=3,
                label="lower bound (relaxation)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("MPC objective")
    ax.set_title(title)
    ax.legend()
    return fig
