"""The result every method returns (SPEC §6 statuses)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATUSES = ("optimal", "max_iterations", "infeasible", "solver_error", "invalid_input")


@dataclass
class SolveResult:
    """Outcome of one MPC solve.

    ``objective`` is always SPEC's J evaluated by the problem itself at ``inputs``, so that
    values compare across methods; ``iterations`` counts outer iterations and
    ``qp_iterations`` the inner QP solver iterations; ``solve_time`` is the time spent in
    solvers, ``wall_time`` the whole call.
    """

    status: str
    objective: float
    inputs: np.ndarray
    iterations: int
    solve_time: float
    method: str = ""
    solver: str = ""
    qp_iterations: int = 0
    wall_time: float = 0.0
    message: str = ""
    history: list[dict] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.status == "optimal"
