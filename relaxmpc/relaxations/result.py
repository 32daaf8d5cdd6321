"""The result of a lower bound."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GAP_FLOOR = 1e-8  # the denominator of a relative gap never goes below this (J = 0 is the only case)
CERTIFY_GAP = 1e-4  # an answer is certified globally optimal when J - LB <= CERTIFY_GAP |J| ...
CERTIFY_ABS_GAP = 1e-6  # ... or when J - LB <= CERTIFY_ABS_GAP (the rule of :func:`certifies`)


def relative_gap(objective: float, lower_bound: float) -> float:
    """``(J - LB) / max(|J|, GAP_FLOOR)``: the gap relative to the answer itself, also when J is
    small (a 45 % gap at J = 1.8e-4 is 0.45, not 1e-4). ``inf`` when either is not finite;
    ``nan`` when the bound is above J beyond rounding (the bound or J is wrong: nothing is
    certified by it)."""
    J, lb = float(objective), float(lower_bound)
    if not (np.isfinite(J) and np.isfinite(lb)):
        return float("inf")
    scale = max(abs(J), GAP_FLOOR)
    if lb > J + 1e-9 * scale:
        return float("nan")
    return max(0.0, (J - lb) / scale)


def certifies(objective: float, lower_bound: float, gap: float = CERTIFY_GAP,
              abs_gap: float = CERTIFY_ABS_GAP) -> bool:
    """Whether a valid lower bound proves an answer of objective J optimal: ``J - LB <= gap |J|``
    or ``J - LB <= abs_gap`` (a bound above J beyond rounding proves nothing)."""
    value = relative_gap(objective, lower_bound)
    if not np.isfinite(value):
        return False
    return bool(value <= gap or float(objective) - float(lower_bound) <= abs_gap)


@dataclass
class BoundResult:
    """A lower bound on the distance MPC's J and the candidate extracted from the relaxation.

    Attributes
    ----------
    lower_bound : float
        A valid lower bound on J over the feasible set when ``certified`` (see the relaxation's
        rule); ``-inf`` when the solve failed.
    status : str
        ``"optimal"`` (certified), ``"inaccurate"`` (solved but not certified) or ``"solver_error"``.
    solve_time : float
        Seconds.
    certified : bool
    relaxation : str
        The relaxation's registered name.
    solver : str
        The SDP (or global) solver that computed it.
    primal_objective : float
        The solver's primal value, when it reports one.
    dual_objective : float
        The solver's dual value (before the exact correction, for moment2).
    accuracy : dict
        Residuals, gap, solver status and relaxation-specific details.
    candidate : array (Nc, F, 2) or None
        A feasible input sequence read from the relaxation (first moments, projected).
    candidate_objective : float
    message : str
    """

    lower_bound: float
    status: str
    solve_time: float
    certified: bool
    relaxation: str
    solver: str
    primal_objective: float = float("nan")
    dual_objective: float = float("nan")
    accuracy: dict = field(default_factory=dict)
    candidate: np.ndarray | None = None
    candidate_objective: float = float("nan")
    message: str = ""

    def certified_gap(self, objective: float) -> float:
        """The relative gap (:func:`~relaxmpc.relaxations.result.relative_gap`) of an answer with
        objective J to this bound (``inf`` when the bound is not certified; ``nan`` when it is
        above J)."""
        if not self.certified:
            return float("inf")
        return relative_gap(objective, self.lower_bound)
