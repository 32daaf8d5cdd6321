"""Starts within the input limits: a start outside them (a random start, a warm start shifted
after the plant clipped an input) is projected onto them before the first step, so that no step
QP is infeasible because of where it started."""

from __future__ import annotations

import numpy as np

from ..evaluation.program import program_of
from ..kernels import loop
from ..qp import BlockMatrix, StepQP, get_solver

PROJECTION_TOL = loop.PROJECTION_TOL


def project_start(problem, z0: np.ndarray, workspace: dict | None = None) -> tuple[np.ndarray, bool]:
    """``(z, projected)``: z0 itself when it satisfies the input limits, else its Euclidean
    projection onto them (``min ||z - z0||²`` over the box and rate rows, or the cones of the norm
    set), solved as a step QP with H = I on the block routes (Clarabel for cones)."""
    prog = program_of(problem)
    z0 = np.ascontiguousarray(z0, dtype=float).reshape(-1)
    if prog.limits is None or prog.limits_violation(z0) <= PROJECTION_TOL:
        return z0, False
    n = prog.n
    lb, ub, rate = prog.lim
    cones = None
    if prog.cones:
        from .step import cone_data

        cones = cone_data(prog, z0)
        qp = StepQP(BlockMatrix.identity(prog.layout), np.zeros(n), np.full(n, -np.inf), np.full(n, np.inf), None, None,
                    prog.F * prog.nu, cones=cones)
        route = "clarabel"
    else:
        z = _compiled_projection(prog, z0)
        if z is not None:
            return z, True
        inc = problem.increment_matrix @ z0 - problem.increment_offset
        qp = StepQP(BlockMatrix.identity(prog.layout), np.zeros(n), lb - z0, ub - z0, -rate - inc, rate - inc,
                    prog.F * prog.nu)
        route = "block"
    out = get_solver(route, ("projection", problem.shape_key()), workspace).solve(qp)
    if out.success:
        z = np.clip(z0 + out.z[:n], lb, ub)
        if prog.limits_violation(z) > PROJECTION_TOL:
            z = problem.repair(z)
    else:
        z = problem.interior_point()
    if prog.limits_violation(z) > 1e-9:  # never start outside the limits
        z = problem.interior_point()
    return z, True


def _compiled_projection(prog, z0: np.ndarray) -> np.ndarray | None:
    """The box-and-rate projection by the compiled chain called directly (H = I is its own
    factor, ``relaxmpc.kernels.loop.project``), without the route's Python set-up; None when the
    chain declines or the clipped answer leaves the limits."""
    ok, z = loop.project(z0, prog.lim, prog.previous, prog.lay)
    return z if ok else None
