"""Starts within the input limits: a start outside them (a random start, a warm start shifted
after the plant clipped an input) is projected onto them before the first step, so that no step
QP is infeasible because of where it started."""

from __future__ import annotations

import numpy as np

from ..evaluation.program import program_of
from ..kernels import chain
from ..qp import BlockMatrix, StepQP, get_solver

PROJECTION_TOL = 1e-12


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
    inc = problem.increment_matrix @ z0 - problem.increment_offset
    cones = None
    if prog.cones:
        from .step import cone_data

        cones = cone_data(prog, z0)
        qp = StepQP(BlockMatrix.identity(prog.layout), np.zeros(n), np.full(n, -np.inf), np.full(n, np.inf), None, None,
                    prog.F * prog.nu, cones=cones)
        route = "clarabel"
    else:
        z = _compiled_projection(prog, z0, inc)
        if z is not None:
            return z, True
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


def _compiled_projection(prog, z0: np.ndarray, inc: np.ndarray) -> np.ndarray | None:
    """The box-and-rate projection by the compiled chain called directly (H = I is its own
    factor), without the route's Python set-up (two thirds of a projection's 70 us at N = 3);
    None when the chain declines or the clipped answer leaves the limits."""
    lay = prog.layout
    if prog.projection_work is None:
        F, b, m = lay.n_followers, lay.block, lay.n_off
        eye = np.ascontiguousarray(np.broadcast_to(np.eye(b), (F, b, b)))
        prog.projection_work = (eye, np.zeros((m, b, b)), np.empty((F, b, b)), np.empty((m, b, b)),
                                np.empty((F, b, b)), np.empty((m, b, b)), np.zeros(2 * prog.n, np.int8),
                                np.zeros(prog.n), np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0),
                                np.zeros(0, np.int8))
    eye, zero, rdiag, roff, kdiag, koff, act, g, rind, ridx, rdat, ract = prog.projection_work
    lb, ub, rate = prog.lim
    path, step, *_ = chain.step_qp(eye, zero, eye, zero, prog.lay, g, lb - z0, ub - z0, -rate - inc, rate - inc,
                                   prog.F * prog.nu, rind, ridx, rdat, rdat, act, ract, False, rdiag, roff,
                                   kdiag, koff, 7, chain.DUAL_MAX_VARS, False, np.inf, 0.0)
    if path == chain.FAILED:
        return None
    z = np.clip(z0 + step, lb, ub)
    return z if prog.limits_violation(z) <= PROJECTION_TOL else None
