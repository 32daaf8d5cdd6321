"""The result every method returns (SPEC §6 statuses, plus ``time_limit``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATUSES = ("optimal", "max_iterations", "time_limit", "infeasible", "solver_error", "invalid_input", "dominated")
FEASIBILITY_TOL = 1e-6  # an answer violating a constraint by more is never "optimal"


@dataclass
class SolveResult:
    """Outcome of one MPC solve.

    Attributes
    ----------
    status : str
        One of ``STATUSES``. ``"optimal"`` means a finite, feasible (violation <= 1e-6) answer at
        which the method's own optimality test passed (a local optimum for nonconvex problems).
        ``"dominated"`` marks one start of a multi-start SCP stopped because it could not end
        below a better start (never the status of the returned result).
    objective : float
        The problem's own J evaluated at ``inputs`` (:meth:`relaxmpc.MPCProblem.objective`), so
        that values compare across methods.
    inputs : array (Nc, F, nu)
        The follower inputs (frame R).
    iterations : int
        Outer iterations (SCP steps, NLP iterations, branch-and-bound nodes).
    qp_iterations : int
        Inner QP solver iterations, summed.
    solve_time : float
        Seconds the method spent solving (the whole compiled loop included; not its set-up
        outside the method).
    wall_time : float
        Seconds of the whole :func:`~relaxmpc.solve` call.
    method : str
        The registered method name.
    solver : str
        The QP route or package that solved the last step (SCP: the route that actually solved
        it, a fallback included; ``stats["route_steps"]`` counts the steps of each).
    message : str
        Why the method stopped, in words.
    history : list of dict
        Per-iteration records (``objective``, and for SCP ``radius``, ``step``, ``predicted``,
        ``actual``, ``accepted``).
    stats : dict
        Method-specific statistics (settings used, starts, ...).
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
        """Whether the status is ``optimal``."""
        return self.status == "optimal"

    @classmethod
    def from_inputs(cls, problem, inputs, status: str = "optimal", iterations: int = 0, solve_time: float = 0.0,
                    **fields) -> SolveResult:
        """A result for ``inputs``, its objective evaluated by the problem (for user methods)."""
        U = np.asarray(inputs, dtype=float).reshape(problem.input_shape)
        return cls(status, problem.objective(U), U, iterations, solve_time, **fields)
