"""A convex MPC (affine model, affine least-squares terms, linear constraints: the centroid and
absolute-position problems) as one exact QP, on any QP route."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..modelling.constraints import InputLimits
from ..qp import QP, default_backend, get_route
from .result import SolveResult
from .step_generic import _dense


@dataclass(frozen=True)
class QPSettings:
    """Settings of the exact QP (none beyond the route's own tolerances)."""


def build_qp(problem) -> QP:
    """The QP in z: residuals and Jacobians at z = 0 are exact (everything is affine)."""
    n = problem.n_vars
    z0 = np.zeros(n)
    trajectory = problem.predict(z0)
    blocks = problem.residual_blocks(trajectory)
    P = None
    q = None
    for term, r, J in blocks:
        Jd = _dense(J)
        part_P = term.weight * (Jd.T @ Jd)
        part_q = term.weight * (Jd.T @ r)
        P = part_P if P is None else P + part_P
        q = part_q if q is None else q + part_q
    P, q = 2.0 * P, 2.0 * q
    factor = (np.vstack([np.sqrt(t.weight) * _dense(J) for t, _, J in blocks]),
              np.concatenate([np.sqrt(t.weight) * r for t, r, _ in blocks]))
    lim = problem.input_limits
    rows_A, rows_l, rows_u = [], [], []
    cones = None
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    D, d0 = problem.increment_matrix, problem.increment_offset
    if lim is not None:
        if lim.set == "box":
            lb, ub, rho = lim.tiled(problem)
            rows_A.append(D)
            rows_l.append(d0 - rho)
            rows_u.append(d0 + rho)
        else:
            M = sp.vstack([sp.eye(n, format="csr"), D], format="csr")
            cones = (M, np.concatenate([np.zeros(n), -d0]),
                     np.concatenate([np.full(n // 2, lim.upper[0]), np.full(n // 2, lim.rate[0])]))
    for con in problem.constraints:
        if isinstance(con, InputLimits):
            continue
        values = con.values(trajectory)
        C = _dense(problem.chain(trajectory, con.jacobian(trajectory)))
        rows_A.append(sp.csr_matrix(C))  # values(z) = values(0) + C z <= 0
        rows_l.append(np.full(len(values), -np.inf))
        rows_u.append(-values)
    A = None
    if rows_A:
        A = rows_A[0] if len(rows_A) == 1 else sp.vstack(rows_A, format="csr")
        if A.shape[0] * A.shape[1] <= 40_000:
            A = _dense(A)
    return QP(P, q, lb, ub, A, np.concatenate(rows_l) if rows_l else None,
              np.concatenate(rows_u) if rows_u else None, cones, factor)


def solve_qp(problem, request) -> SolveResult:
    """Solve a convex problem exactly with one QP."""
    start = time.perf_counter()
    backend = request.backend or default_backend(problem.input_set, problem.n_vars)
    route = get_route(backend, ("qp", problem.shape_key()), request.workspace)
    out = route.solve(build_qp(problem))
    if out.success:
        z = problem.repair(out.z)
        status, message = "optimal", out.message
    else:
        z = problem.default_guess().reshape(-1)
        status, message = out.status, out.message
        if status == "infeasible" and problem.constraint_violation(problem.interior_point()) <= 1e-9:
            # a feasible point exists (the input limits' interior point meets every constraint):
            # the route's "infeasible" is a numerical failure, not the truth
            status, message = "solver_error", f"the QP route reported infeasible ({out.message}), but the " \
                                              "problem has a feasible point"
        elif status not in ("infeasible", "max_iterations"):
            status = "solver_error"
    U = z.reshape(problem.input_shape)
    return SolveResult(status, np.nan, U, 1, out.solve_time, solver=backend, qp_iterations=out.iterations,
                       wall_time=time.perf_counter() - start, message=message)
