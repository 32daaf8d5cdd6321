"""A convex MPC (affine model, affine least-squares terms, linear constraints: the centroid and
absolute-position problems) as one exact QP, on any QP route."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..evaluation.program import program_of
from ..kernels import evaluate
from ..kernels.evaluate import GAUSS_NEWTON
from ..qp import BlockMatrix, StepQP, default_route, get_solver
from .result import SolveResult
from .step import cone_data


@dataclass(frozen=True)
class QPSettings:
    """Settings of the exact QP (none beyond the route's own tolerances)."""


def build_qp(problem) -> StepQP:
    """The QP in z (δ from z = 0): the Gauss-Newton model of affine terms is exact, the
    constraints' linearization at 0 is the constraint itself."""
    prog = program_of(problem)
    n = prog.n
    z0 = np.zeros(n)
    point = prog.point(z0)
    H = BlockMatrix.zeros(prog.layout)
    g = np.zeros(n)
    evaluate.model_blocks(z0, point.P, point.S, prog.model, prog.costs, prog.lay, GAUSS_NEWTON, 1.0, H.diag, H.off,
                          g)
    if prog.user_costs:
        point.user_model(H, g)
    lb, ub, rate = prog.lim
    lo, hi, dlo, dhi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    evaluate.step_bounds(z0, prog.previous, lb, ub, rate, np.inf, lo, hi, dlo, dhi)
    rows = upper = None
    if prog.has_rows:
        rows, values, _ = point.rows(lo, hi, -1.0)
        upper = -values
        if rows.shape[0] == 0:
            rows = upper = None
    cones = cone_data(prog, z0) if prog.cones else None
    return StepQP(H, g, lo, hi, dlo if prog.rate_rows else None, dhi if prog.rate_rows else None, prog.F * prog.nu,
                  rows, upper, False, 0.0, cones)


def solve_qp(problem, request) -> SolveResult:
    """Solve a convex problem exactly with one QP."""
    start = time.perf_counter()
    route = request.backend or default_route(problem.input_set == "norm")
    solver = get_solver(route, ("qp", problem.shape_key()), request.workspace)
    out = solver.solve(build_qp(problem))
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
        elif status not in ("infeasible", "max_iterations", "time_limit"):
            status = "solver_error"
    U = z.reshape(problem.input_shape)
    elapsed = time.perf_counter() - start
    return SolveResult(status, np.nan, U, 1, elapsed, solver=out.route or route, qp_iterations=out.iterations,
                       wall_time=elapsed, message=message, stats={"qp_time": out.solve_time})
