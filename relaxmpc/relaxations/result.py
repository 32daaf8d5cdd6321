"""The result of a lower bound."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
    relaxation, solver : str
    primal_objective, dual_objective : float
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
        """``(J - LB) / max(1, |J|)`` for an answer with objective J."""
        return (objective - self.lower_bound) / max(1.0, abs(objective))
