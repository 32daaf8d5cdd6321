"""The SCvx trust-region rules shared by both SCP loops: the stopping test and the ratio test."""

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
