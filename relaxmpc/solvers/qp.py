"""The centroid MPC as one exact QP (SPEC §3), on any QP route."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..backends import QPShape, default_backend, get_qp
from ..problems import CentroidMPC
from .result import SolveResult


@dataclass(frozen=True)
class QPSettings:
    """Settings of the centroid QP (none beyond the backend's own tolerances)."""


def residual_qp_shape(problem, trust_region: bool) -> QPShape:
    return QPShape(problem.n_residuals, problem.n_vars, problem.n_followers,
                   problem.control_horizon, problem.input_set, trust_region)


def solve_qp(problem: CentroidMPC, backend: str | None = None,
             settings: QPSettings | None = None, workspace: dict | None = None) -> SolveResult:
    """Solve the centroid QP exactly: the residual is affine, so one QP is the whole problem."""
    start = time.perf_counter()
    backend = backend or default_backend(problem.input_set, problem.n_vars)
    qp = get_qp(residual_qp_shape(problem, trust_region=False), backend, workspace)
    z_free = np.zeros(problem.n_vars)
    X = problem.features(z_free)
    A = problem.jacobian_from_features(X)  # dense for small problems
    c = problem.residuals_from_features(X)
    out = qp.solve(A, c, problem.increment_offset, problem.q, problem.r, problem.v_lim,
                   problem.rate_limit)
    if out.success:
        z = problem.repair(out.z)
        status = "optimal"
    else:
        z = problem.default_guess().reshape(-1)
        status = out.status if out.status in ("infeasible", "max_iterations") else "solver_error"
    U = z.reshape(problem.input_shape)
    return SolveResult(status, problem.objective(U), U, 1, out.solve_time, method="qp",
                       solver=backend, qp_iterations=out.iterations,
                       wall_time=time.perf_counter() - start, message=out.message)
