"""SciPy's SLSQP on the problem's own objective and gradient: a general-purpose NLP baseline, and
the one method that calls a problem subclass's overridden ``objective``/``gradient``."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..modelling.constraints import InputLimits
from .result import SolveResult


@dataclass(frozen=True)
class SLSQPSettings:
    """SLSQP settings: iteration limit, ``ftol`` and a wall-clock ``time_limit`` (seconds)."""

    max_iterations: int = 500
    tolerance: float = 1e-12
    time_limit: float = math.inf

    def __post_init__(self) -> None:
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, int) or self.max_iterations < 1:
            raise InvalidInputError("slsqp.max_iterations", f"must be a positive integer, got {self.max_iterations!r}")
        for name in ("tolerance", "time_limit"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise InvalidInputError(f"slsqp.{name}", f"must be positive, got {value!r}")


def _constraints(problem):
    """SciPy constraint dicts (``fun(z) >= 0``) and bounds from the problem's constraints."""
    D = problem.increment_matrix.toarray()
    d0 = problem.increment_offset
    n = problem.n_vars
    bounds, out = None, []
    lim = problem.input_limits
    if lim is not None and lim.set == "box":
        lo, hi, rho = lim.tiled(problem)
        bounds = list(zip(lo, hi))
        out += [{"type": "ineq", "fun": lambda z: rho - (D @ z - d0), "jac": lambda z: -D},
                {"type": "ineq", "fun": lambda z: rho + (D @ z - d0), "jac": lambda z: D}]
    elif lim is not None:
        def norm_con(M, offset, limit):
            def fun(z):
                p = (M @ z - offset).reshape(-1, 2)
                return limit**2 - np.sum(p * p, axis=1)

            def jac(z):
                p = (M @ z - offset).reshape(-1, 2)
                J = np.zeros((len(p), n))
                for kf in range(len(p)):
                    J[kf] = -2.0 * p[kf] @ M[2 * kf: 2 * kf + 2]
                return J

            return {"type": "ineq", "fun": fun, "jac": jac}

        v, rho = lim.cone_limits(problem)
        out += [norm_con(np.eye(n), np.zeros(n), v), norm_con(D, d0, rho)]
    for con in problem.constraints:
        if isinstance(con, InputLimits):
            continue

        def fun(z, con=con):
            return -con.values(problem.predict(z))

        def jac(z, con=con):
            t = problem.predict(z)
            return -problem.chain(t, con.jacobian(t)).toarray()

        out.append({"type": "ineq", "fun": fun, "jac": jac})
    return bounds, out


def solve_slsqp(problem, request) -> SolveResult:
    """Minimize J with SLSQP; box limits as bounds, rate, norm and other constraints as
    inequalities with their Jacobians."""
    settings = request.settings
    start = time.perf_counter()
    z0 = request.initial_guess
    bounds, constraints = _constraints(problem)
    history = [{"iteration": 0, "objective": problem.objective(z0)}]

    def record(z):
        history.append({"iteration": len(history), "objective": problem.objective(z)})
        if request.deadline < math.inf and time.perf_counter() > request.deadline:
            raise StopIteration

    t0 = time.perf_counter()
    from scipy.optimize import minimize  # loaded on use: 0.2 s of every start-up otherwise

    sol = minimize(problem.objective, z0, jac=lambda z: np.asarray(problem.gradient(z)).reshape(-1), method="SLSQP",
                   bounds=bounds, constraints=constraints, callback=record,
                   options={"maxiter": settings.max_iterations, "ftol": settings.tolerance})
    solve_time = time.perf_counter() - t0
    z = sol.x
    if sol.status == 99:
        status = "time_limit"
    elif np.all(np.isfinite(z)) and problem.constraint_violation(z) <= 1e-6:
        status = "optimal" if sol.status == 0 else ("max_iterations" if sol.status == 9 else "solver_error")
    else:
        status, z = "solver_error", z0
    U = z.reshape(problem.input_shape)
    return SolveResult(status, math.nan, U, int(sol.nit), solve_time, solver="scipy",
                       wall_time=time.perf_counter() - start, message=str(sol.message), history=history)
