"""SciPy's SLSQP on the MPC problem with exact gradients: a general-purpose NLP baseline."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..problems import MPCProblem
from .result import SolveResult


@dataclass(frozen=True)
class SLSQPSettings:
    max_iterations: int = 500
    tolerance: float = 1e-12


def solve_slsqp(problem: MPCProblem, backend: str | None = None, settings: SLSQPSettings | None = None,
                initial_guess: np.ndarray | None = None, workspace: dict | None = None) -> SolveResult:
    """Minimize J with SLSQP; box constraints as bounds, rate (and norm) constraints as
    inequalities with their Jacobians."""
    settings = settings or SLSQPSettings()
    start = time.perf_counter()
    z0 = (problem.default_guess() if initial_guess is None else np.asarray(initial_guess, float)).reshape(-1)
    D = problem.increment_matrix.toarray()
    d0, rate, v = problem.increment_offset, problem.rate_limit, problem.v_lim
    n = problem.n_vars
    if problem.input_set == "box":
        bounds = [(-v, v)] * n
        constraints = [
            {"type": "ineq", "fun": lambda z: rate - (D @ z - d0), "jac": lambda z: -D},
            {"type": "ineq", "fun": lambda z: rate + (D @ z - d0), "jac": lambda z: D},
        ]
    else:
        bounds = None

        def norm_con(M, offset, limit):
            def fun(z):
                p = (M @ z - offset).reshape(-1, 2)
                return limit**2 - np.sum(p * p, axis=1)

            def jac(z):
                p = (M @ z - offset).reshape(-1, 2)
                J = np.zeros((len(p), n))
                for kf in range(len(p)):
                    J[kf] = -2.0 * p[kf] @ M[2 * kf : 2 * kf + 2]
                return J

            return {"type": "ineq", "fun": fun, "jac": jac}

        constraints = [norm_con(np.eye(n), np.zeros(n), v), norm_con(D, d0, rate)]
    history = [{"iteration": 0, "objective": problem.objective(z0)}]

    def record(z):
        history.append({"iteration": len(history), "objective": problem.objective(z)})

    t0 = time.perf_counter()
    sol = minimize(problem.objective, z0, jac=lambda z: problem.gradient(z), method="SLSQP",
                   bounds=bounds, constraints=constraints, callback=record,
                   options={"maxiter": settings.max_iterations, "ftol": settings.tolerance})
    solve_time = time.perf_counter() - t0
    z = sol.x
    if np.all(np.isfinite(z)) and problem.constraint_violation(z) <= 1e-6:
        status = "optimal" if sol.status == 0 else ("max_iterations" if sol.status == 9 else "solver_error")
    else:
        status, z = "solver_error", z0
    U = z.reshape(problem.input_shape)
    return SolveResult(status, problem.objective(U), U, int(sol.nit), solve_time, method="slsqp",
                       solver="scipy", wall_time=time.perf_counter() - start, message=str(sol.message),
                       history=history)
