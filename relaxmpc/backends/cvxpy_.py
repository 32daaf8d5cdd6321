"""The residual QP in CVXPY, parametrized (DPP) so that it is compiled once per problem shape.

Both MPC methods need the same convex problem,

    minimize    q ||w||^2 + r ||D z - d0||^2
    subject to  w = c + A z,
                z in the input set, D z - d0 in the rate set,
                |z - z_center| <= radius           (trust region, SCP only)

with ``A`` the residual Jacobian (SCP's Gauss-Newton model) or the constant prediction map
(the centroid QP, where the model is exact).
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from ..errors import SolverNotFoundError
from . import QPResult, QPShape

# Tight tolerances: the SCP's stopping test relies on the QP's solution being accurate.
SOLVER_OPTIONS = {
    "clarabel": (cp.CLARABEL, {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10,
                               "tol_ktratio": 1e-8, "max_iter": 200}),
    "piqp": (cp.PIQP, {"eps_abs": 1e-10, "eps_rel": 1e-11, "max_iter": 500}),
    "osqp": (cp.OSQP, {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000, "polishing": True,
                       "polish_refine_iter": 10}),
}
SOC_CAPABLE = {"clarabel"}
# CVXPY's OSQP warm start updates the lower and upper bounds in two calls; when the trust region
# moves, the intermediate l > u is rejected by OSQP ("Problem data validation") and the old
# bounds are kept, so OSQP is set up afresh for every solve.
NO_WARM_START = {"osqp"}

_STATUS = {
    cp.OPTIMAL: "optimal",
    cp.OPTIMAL_INACCURATE: "optimal_inaccurate",
    cp.INFEASIBLE: "infeasible",
    cp.INFEASIBLE_INACCURATE: "infeasible",
    cp.USER_LIMIT: "max_iterations",
}


class CvxpyResidualQP:
    """A compiled, parametrized residual QP for one :class:`QPShape`, solved by one solver."""

    def __init__(self, shape: QPShape, solver: str = "clarabel"):
        if solver not in SOLVER_OPTIONS:
            raise SolverNotFoundError(
                f"unknown CVXPY solver {solver!r}; available: {', '.join(SOLVER_OPTIONS)}"
            )
        if solver not in cp.installed_solvers() and SOLVER_OPTIONS[solver][0] not in cp.installed_solvers():
            raise SolverNotFoundError(f"CVXPY solver {solver!r} is not installed (pip install {solver})")
        if shape.input_set == "norm" and solver not in SOC_CAPABLE:
            raise SolverNotFoundError(
                f"input_set 'norm' needs second-order cones; {solver!r} solves QPs only "
                f"(use one of {sorted(SOC_CAPABLE)})"
            )
        self.shape, self.solver = shape, solver
        n, nf, Nc = shape.n_vars, shape.n_followers, shape.control_horizon
        Dm = np.eye(Nc) - np.eye(Nc, k=-1)
        D = np.kron(Dm, np.eye(2 * nf))

        self.z = cp.Variable(n, name="z")
        w = cp.Variable(shape.n_residuals, name="w")
        self.A = cp.Parameter((shape.n_residuals, n), name="A")
        self.c = cp.Parameter(shape.n_residuals, name="c")
        self.d0 = cp.Parameter(n, name="d0")
        self.q = cp.Parameter(nonneg=True, name="q")
        self.r = cp.Parameter(nonneg=True, name="r")
        self.v_lim = cp.Parameter(nonneg=True, name="v_lim")
        self.rate = cp.Parameter(nonneg=True, name="rate")
        # Auxiliary variables keep each parameter outside the squared norms (DPP).
        increments = cp.Variable(n, name="increments")
        constraints = [w == self.c + self.A @ self.z, increments == D @ self.z - self.d0]
        if shape.input_set == "box":
            constraints += [cp.abs(self.z) <= self.v_lim, cp.abs(increments) <= self.rate]
        else:
            constraints += [
                cp.norm(cp.reshape(self.z, (Nc * nf, 2), order="C"), 2, axis=1) <= self.v_lim,
                cp.norm(cp.reshape(increments, (Nc * nf, 2), order="C"), 2, axis=1) <= self.rate,
            ]
        if shape.trust_region:
            self.center = cp.Parameter(n, name="center")
            self.radius = cp.Parameter(nonneg=True, name="radius")
            constraints.append(cp.abs(self.z - self.center) <= self.radius)
        objective = cp.Minimize(self.q * cp.sum_squares(w) + self.r * cp.sum_squares(increments))
        self.problem = cp.Problem(objective, constraints)
        assert self.problem.is_dpp()

    def solve(self, A, c, d0, q, r, v_lim, rate, center=None, radius=None, warm_start=True) -> QPResult:
        """Solve for the given data; returns the minimizer and solver statistics."""
        self.A.value = A.toarray() if sp.issparse(A) else np.asarray(A)
        self.c.value = np.asarray(c)
        self.d0.value = np.asarray(d0)
        self.q.value, self.r.value = float(q), float(r)
        self.v_lim.value, self.rate.value = float(v_lim), float(rate)
        if self.shape.trust_region:
            self.center.value = np.asarray(center)
            self.radius.value = float(radius)
        name, options = SOLVER_OPTIONS[self.solver]
        start = time.perf_counter()
        try:
            self.problem.solve(solver=name, warm_start=warm_start and self.solver not in NO_WARM_START,
                               **options)
        except cp.SolverError as exc:
            return QPResult(None, "solver_error", 0, time.perf_counter() - start, str(exc))
        wall = time.perf_counter() - start
        stats = self.problem.solver_stats
        status = _STATUS.get(self.problem.status, "solver_error")
        z = None if self.z.value is None else np.array(self.z.value)
        return QPResult(z, status, int(stats.num_iters or 0), float(stats.solve_time or wall), "",
                        wall_time=wall)
