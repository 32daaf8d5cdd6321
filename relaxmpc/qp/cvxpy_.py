"""The QP in CVXPY, parametrized (DPP) so that it is compiled once per QP shape: the readable
reference every native route is tested against::

    minimize    ||F x + f||²                    (a least-squares QP: the Gauss-Newton step, the
                or ½ ||W x||² + qᵀx              centroid QP), else with P = WᵀW factored here
    subject to  lb <= x <= ub,  l <= A x <= u,  ||M_c x + e_c|| <= ρ_c
"""

from __future__ import annotations

import time
import warnings

import cvxpy as cp
import numpy as np
import scipy.linalg as la

from ..errors import AccuracyWarning, SolverNotFoundError, UnsupportedProblemError
from .form import QP, QPResult, as_library_qp, dense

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
_STATUS = {cp.OPTIMAL: "optimal", cp.OPTIMAL_INACCURATE: "optimal_inaccurate", cp.INFEASIBLE: "infeasible",
           cp.INFEASIBLE_INACCURATE: "infeasible", cp.USER_LIMIT: "max_iterations"}


def psd_factor(P: np.ndarray) -> np.ndarray:
    """W with ``WᵀW = P`` (Cholesky when P is positive definite, else from its eigenvalues)."""
    try:
        return la.cholesky(P, lower=False)
    except la.LinAlgError:
        w, V = np.linalg.eigh(0.5 * (P + P.T))
        return (V * np.sqrt(np.maximum(w, 0.0))).T


_SAID: set[str] = set()


def solve_quietly(problem, what: str, consequence: str, **options):
    """``problem.solve(**options)`` with CVXPY's "Solution may be inaccurate. Try another solver…"
    replaced by one line of relaxmpc's own (once per kind of problem and process): what was
    inaccurate and what that means for the result."""
    from .form import quiet_native_output

    with warnings.catch_warnings(), quiet_native_output():
        warnings.filterwarnings("ignore", message="Solution may be inaccurate")
        warnings.filterwarnings("ignore", message="The default value of raise_error")
        value = problem.solve(**options)
    if problem.status == cp.OPTIMAL_INACCURATE and what not in _SAID:
        _SAID.add(what)
        warnings.warn(f"{what} ended optimal_inaccurate (solver tolerances not reached); "
                      f"{consequence}", AccuracyWarning, stacklevel=3)
    return value


class _Compiled:
    """One parametrized CVXPY problem for one QP signature."""

    def __init__(self, qp: QP, solver: str):
        n = qp.n
        self.x = cp.Variable(n, name="x")
        self.up = np.flatnonzero(np.isfinite(qp.ub))
        self.lo = np.flatnonzero(np.isfinite(qp.lb))
        self.ub = cp.Parameter(len(self.up), name="ub")
        self.lb = cp.Parameter(len(self.lo), name="lb")
        constraints = []
        if len(self.up):
            constraints.append(self.x[self.up] <= self.ub)
        if len(self.lo):
            constraints.append(self.x[self.lo] >= self.lb)
        self.least_squares = qp.factor is not None
        k = qp.factor[0].shape[0] if self.least_squares else n
        self.F = cp.Parameter((k, n), name="F")
        self.f = cp.Parameter(k, name="f")
        w = cp.Variable(k, name="w")  # keeps each parameter outside the squared norm (DPP)
        constraints.append(w == self.F @ self.x + self.f)
        if self.least_squares:
            objective = cp.sum_squares(w)
        else:
            self.q = cp.Parameter(n, name="q")
            objective = 0.5 * cp.sum_squares(w) + self.q @ self.x
        if qp.A is not None:
            m = qp.A.shape[0]
            self.A = cp.Parameter((m, n), name="A")
            self.row_up = np.flatnonzero(np.isfinite(qp.u))
            self.row_lo = np.flatnonzero(np.isfinite(qp.l))
            self.u = cp.Parameter(len(self.row_up), name="u")
            self.l = cp.Parameter(len(self.row_lo), name="l")
            Ax = cp.Variable(m, name="Ax")
            constraints.append(Ax == self.A @ self.x)
            if len(self.row_up):
                constraints.append(Ax[self.row_up] <= self.u)
            if len(self.row_lo):
                constraints.append(Ax[self.row_lo] >= self.l)
        if qp.cones is not None:
            c = len(qp.cones[2])
            self.M = cp.Parameter((2 * c, n), name="M")
            self.e = cp.Parameter(2 * c, name="e")
            self.rho = cp.Parameter(c, nonneg=True, name="rho")
            v = cp.Variable(2 * c, name="v")
            constraints += [v == self.M @ self.x + self.e,
                            cp.norm(cp.reshape(v, (c, 2), order="C"), 2, axis=1) <= self.rho]
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        assert self.problem.is_dpp()

    def load(self, qp: QP) -> None:
        if len(self.up):
            self.ub.value = qp.ub[self.up]
        if len(self.lo):
            self.lb.value = qp.lb[self.lo]
        if self.least_squares:
            self.F.value = dense(qp.factor[0])
            self.f.value = np.asarray(qp.factor[1], dtype=float)
        else:
            self.F.value = psd_factor(dense(qp.P))
            self.f.value = np.zeros(qp.n)
            self.q.value = np.asarray(qp.q, dtype=float)
        if qp.A is not None:
            self.A.value = dense(qp.A)
            if len(self.row_up):
                self.u.value = qp.u[self.row_up]
            if len(self.row_lo):
                self.l.value = qp.l[self.row_lo]
        if qp.cones is not None:
            M, e, rho = qp.cones
            self.M.value, self.e.value, self.rho.value = dense(M), np.asarray(e, float), np.asarray(rho, float)


DPP_MAX_VARS = 120


def _direct(qp: QP):
    """The QP as a CVXPY problem with constant (sparse) data."""
    import scipy.sparse as sp

    n = qp.n
    x = cp.Variable(n, name="x")
    P = sp.csc_matrix(qp.P)
    objective = 0.5 * cp.quad_form(x, cp.psd_wrap(P)) + qp.q @ x
    constraints = []
    up, lo = np.flatnonzero(np.isfinite(qp.ub)), np.flatnonzero(np.isfinite(qp.lb))
    if up.size:
        constraints.append(x[up] <= qp.ub[up])
    if lo.size:
        constraints.append(x[lo] >= qp.lb[lo])
    if qp.A is not None:
        A = sp.csr_matrix(qp.A)
        ru, rl = np.flatnonzero(np.isfinite(qp.u)), np.flatnonzero(np.isfinite(qp.l))
        if ru.size:
            constraints.append(A[ru] @ x <= qp.u[ru])
        if rl.size:
            constraints.append(A[rl] @ x >= qp.l[rl])
    if qp.cones is not None:
        M, e, rho = qp.cones
        M = sp.csr_matrix(M)
        for c in range(len(rho)):
            constraints.append(cp.norm(M[2 * c:2 * c + 2] @ x + e[2 * c:2 * c + 2]) <= rho[c])
    return cp.Problem(cp.Minimize(objective), constraints), x


class CvxpyRoute:
    """Any :class:`~relaxmpc.qp.QP` through CVXPY with Clarabel, PIQP or OSQP."""

    def __init__(self, solver: str = "clarabel"):
        if solver not in SOLVER_OPTIONS:
            raise SolverNotFoundError(f"unknown CVXPY solver {solver!r}; available: {', '.join(SOLVER_OPTIONS)}")
        name = SOLVER_OPTIONS[solver][0]
        if name not in cp.installed_solvers():
            raise SolverNotFoundError(f"CVXPY solver {solver!r} is not installed (pip install {solver})")
        self.solver = solver
        self.compiled: dict = {}

    def solve(self, step_qp) -> QPResult:
        """Solve a :class:`~relaxmpc.qp.StepQP` (or a :class:`~relaxmpc.qp.QP`) through its CVXPY
        formulation (DPP parameters updated in place, the problem built once per structure): a
        :class:`~relaxmpc.qp.QPResult`."""
        qp, n_out = as_library_qp(step_qp, dense_form=False)
        if qp.cones is not None and self.solver not in SOC_CAPABLE:
            raise UnsupportedProblemError(f"cvxpy-{self.solver}", ["second-order cones (input_set 'norm')"])
        name, options = SOLVER_OPTIONS[self.solver]
        if qp.n <= DPP_MAX_VARS:  # small: one parametrized problem per structure, updated in place
            key = qp.signature()
            if key not in self.compiled:
                self.compiled[key] = _Compiled(qp, self.solver)
            c = self.compiled[key]
            c.load(qp)
            problem, x = c.problem, c.x
        else:  # large: the parametrized form's coefficient tensors grow as n³; state it directly
            problem, x = _direct(qp)
        start = time.perf_counter()
        try:
            solve_quietly(problem, "a step QP (cvxpy-" + self.solver + ")",
                          "the step is kept only if the true objective then decreases",
                          solver=name, warm_start=self.solver not in NO_WARM_START, **options)
        except cp.SolverError as exc:
            return QPResult(None, "solver_error", 0, time.perf_counter() - start, str(exc),
                            route=f"cvxpy-{self.solver}")
        wall = time.perf_counter() - start
        stats = problem.solver_stats
        status = _STATUS.get(problem.status, "solver_error")
        z = None if x.value is None else np.array(x.value[:n_out])
        return QPResult(z, status, int(stats.num_iters or 0), float(stats.solve_time or wall), "", wall_time=wall,
                        route=f"cvxpy-{self.solver}")
