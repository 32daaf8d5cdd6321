"""The SCvx trust-region rules shared by both SCP loops: the stopping and ratio tests, the history
records and the end states."""

from __future__ import annotations

import numpy as np


def converged(settings, feasible: bool, predicted: float, step: float, objective: float) -> bool:
    """Stop: the QP predicts less decrease than ``tol_decrease * max(1, J)`` and the step is
    shorter than ``tol_step`` (from a feasible iterate)."""
    return feasible and predicted <= settings.tol_decrease * max(1.0, objective) and step <= settings.tol_step


def ratio_test(settings, feasible: bool, predicted: float, actual: float, radius: float, step: float,
               max_radius: float) -> tuple[bool, float]:
    """``(accepted, new radius)`` from the ratio of actual to predicted decrease: reject below
    rho0, shrink below rho1, grow above rho2. From an infeasible start the step is accepted and
    the radius kept."""
    rho = actual / predicted if predicted > 0 else (1.0 if actual >= 0 else -np.inf)
    if not feasible:
        return True, radius
    if rho < settings.rho1:
        radius = settings.shrink * min(radius, step)
    elif rho > settings.rho2:
        radius = min(max_radius, max(radius, settings.grow * step))
    return rho >= settings.rho0, radius


CONVERGED = ("optimal", "predicted decrease and step below tolerance")
COLLAPSED = ("optimal", "trust region collapsed: no further decrease possible")


def unfinished(settings) -> tuple[str, str]:
    """The end state when the iteration limit is reached."""
    return "max_iterations", f"no convergence in {settings.max_iterations} iterations"


def qp_failed(out, iteration: int) -> tuple[str, str]:
    """The end state after a step QP without a solution."""
    status = "infeasible" if out.status == "infeasible" else "solver_error"
    return status, f"QP {out.status} at iteration {iteration} {out.message}".strip()


def record(iteration: int, objective: float, radius: float, step: float = 0.0, predicted: float = np.nan,
           actual: float = np.nan, accepted: bool = True) -> dict:
    """One entry of an SCP history (iteration 0: the start; a restart: an accepted entry without
    a step)."""
    return dict(iteration=iteration, objective=objective, predicted=predicted, actual=actual, radius=radius,
                step=step, accepted=accepted)
