"""The residual QP built directly in NumPy/SciPy and solved by PIQP or Clarabel through their own
APIs, set up once per shape and updated in place (the fast path; CVXPY is the reference).

Two formulations of the same QP (see :mod:`relaxmpc.backends.cvxpy_`):

* condensed (small problems, PIQP dense): ``min 1/2 z^T P z + g^T z`` with
  ``P = 2 (q A^T A + r D^T D)``, ``g = 2 (q A^T c - r D^T d0)``;
* lifted (large problems, PIQP sparse and Clarabel): variables ``(z, w)`` with the constant
  ``P = blkdiag(2 r D^T D, 2 q I)`` and the sparse equality ``w - A z = c``, whose pattern is the
  Jacobian's (fixed per shape), so an update rewrites one data array.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import SolverNotFoundError
from . import QPResult

DENSE_MAX_VARS = 120
DENSE_PRODUCT_MAX = 40_000  # entries of A below which a dense A^T A is faster than a sparse one


def _increment_matrix(n_followers: int, control_horizon: int) -> sp.csc_matrix:
    Dm = sp.eye(control_horizon) - sp.eye(control_horizon, k=-1)
    return sp.csc_matrix(sp.kron(Dm, sp.eye(2 * n_followers)))


def _bounds(shape, v_lim, center, radius):
    n = shape.n_vars
    lo, hi = np.full(n, -v_lim), np.full(n, v_lim)
    if shape.trust_region:
        lo = np.maximum(lo, center - radius)
        hi = np.minimum(hi, center + radius)
    return lo, hi


class _Triplets:
    """COO triplets assembled into a CSC matrix once; ``slots[t]`` is where triplet t lands."""

    def __init__(self, rows, cols, vals, shape):
        rows, cols, vals = (np.concatenate(a) for a in (rows, cols, vals))
        order = np.lexsort((rows, cols))
        self.indices = rows[order].astype(np.int64)
        self.indptr = np.searchsorted(cols[order], np.arange(shape[1] + 1))
        self.data = vals[order].astype(float)
        self.slots = np.empty_like(order)
        self.slots[order] = np.arange(len(order))
        self.shape = shape

    def matrix(self) -> sp.csc_matrix:
        return sp.csc_matrix((self.data.copy(), self.indices, self.indptr), shape=self.shape)


class LiftedLayout:
    """The lifted QP's sparse structure for one Jacobian pattern: where ``-A`` lands."""

    def __init__(self, shape, A: sp.csr_matrix, row_offset: int, extra_rows, extra_cols, extra_vals,
                 n_rows: int):
        n, m = shape.n_vars, shape.n_residuals
        Acoo = A.tocoo()
        self.n_jac = Acoo.nnz
        self.pattern = (A.indptr.copy(), A.indices.copy())
        rows = [row_offset + Acoo.row, row_offset + np.arange(m)] + list(extra_rows)
        cols = [Acoo.col, n + np.arange(m)] + list(extra_cols)
        vals = [-Acoo.data, np.ones(m)] + list(extra_vals)
        self.triplets = _Triplets(rows, cols, vals, (n_rows, n + m))
        # CSR data order -> COO order is the identity for a canonical CSR
        self.jac_slots = self.triplets.slots[: self.n_jac]

    def same_pattern(self, A: sp.csr_matrix) -> bool:
        return (A.nnz == self.n_jac and np.array_equal(A.indptr, self.pattern[0])
                and np.array_equal(A.indices, self.pattern[1]))

    def update(self, A: sp.csr_matrix) -> sp.csc_matrix:
        self.triplets.data[self.jac_slots] = -A.data
        return self.triplets.matrix()


def _lifted_cost(shape, D, q, r, d0):
    m = shape.n_residuals
    P = sp.block_diag([2.0 * r * (D.T @ D), 2.0 * q * sp.eye(m)], format="csc")
    g = np.concatenate([-2.0 * r * (D.T @ d0), np.zeros(m)])
    return sp.triu(P, format="csc"), g


def _as_csr(A) -> sp.csr_matrix:
    return A if sp.issparse(A) and A.format == "csr" else sp.csr_matrix(A)


class _FixedUpper:
    """The upper triangle of ``AᵀA + DᵀD`` in a pattern fixed by the Jacobian's structure.

    SciPy drops entries that happen to be zero, but an in-place solver update needs the same
    pattern every time; values are placed by sorted linear index into the structural pattern.
    """

    def __init__(self, DtD: sp.csc_matrix):
        self.DtD_pattern = DtD
        self.pattern = None

    def _build(self, A: sp.csr_matrix) -> None:
        ones = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)
        structure = sp.triu(sp.csc_matrix(ones.T @ ones + abs(self.DtD_pattern)), format="csc")
        structure.sort_indices()
        cols = np.repeat(np.arange(structure.shape[1]), np.diff(structure.indptr))
        self.keys = cols * structure.shape[0] + structure.indices
        self.pattern = (structure.indices.copy(), structure.indptr.copy(), structure.shape)
        self.a_pattern = (A.indptr.copy(), A.indices.copy())

    def values(self, P_full, A: sp.csr_matrix) -> sp.csc_matrix:
        if self.pattern is None or not (np.array_equal(A.indptr, self.a_pattern[0])
                                        and np.array_equal(A.indices, self.a_pattern[1])):
            self._build(A)
        upper = sp.triu(sp.csc_matrix(P_full), format="csc")
        upper.sort_indices()
        cols = np.repeat(np.arange(upper.shape[1]), np.diff(upper.indptr))
        slots = np.searchsorted(self.keys, cols * upper.shape[0] + upper.indices)
        data = np.zeros(len(self.keys))
        data[slots] = upper.data
        indices, indptr, shape = self.pattern
        return sp.csc_matrix((data, indices, indptr), shape=shape)


# ---------------------------------------------------------------------------- PIQP
_PIQP_STATUS = {"PIQP_SOLVED": "optimal", "PIQP_MAX_ITER_REACHED": "max_iterations",
                "PIQP_PRIMAL_INFEASIBLE": "infeasible", "PIQP_DUAL_INFEASIBLE": "infeasible"}


def _piqp_settings(solver) -> None:
    s = solver.settings
    s.eps_abs, s.eps_rel = 1e-10, 1e-11
    s.eps_duality_gap_abs, s.eps_duality_gap_rel = 1e-10, 1e-11
    s.max_iter = 500
    s.verbose = False


def _piqp_load(solver, make, P, c, G, h_l, h_u, x_l, x_u):
    """``solver`` updated in place with a QP of its shape, or (None) ``make()`` set up with it."""
    if solver is None:
        solver = make()
        _piqp_settings(solver)
        solver.setup(P, c, None, None, G, h_l, h_u, x_l, x_u)
    else:
        solver.update(P=P, c=c, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
    return solver


def _piqp_solve(solver, start: float, n_vars: int) -> QPResult:
    """Solve a set-up PIQP solver and map its result (the first ``n_vars`` entries of x)."""
    status = solver.solve()
    result = solver.result
    wall = time.perf_counter() - start
    mapped = _PIQP_STATUS.get(status.name, "solver_error")
    z = np.array(result.x[:n_vars]) if mapped in ("optimal", "max_iterations") else None
    return QPResult(z, mapped, int(result.info.iter), float(result.info.run_time) or wall,
                    "" if mapped == "optimal" else status.name, wall_time=wall)


class PiqpResidualQP:
    """PIQP through its own API on the condensed QP: dense for small problems, sparse otherwise."""

    def __init__(self, shape, dense: bool | None = None):
        import piqp

        if shape.input_set != "box":
            raise SolverNotFoundError("native-piqp handles input_set 'box' only; use native-clarabel")
        self.piqp, self.shape = piqp, shape
        self.dense = shape.n_vars <= DENSE_MAX_VARS if dense is None else dense
        self.D = _increment_matrix(shape.n_followers, shape.control_horizon)
        self.D_dense = self.D.toarray()
        self._DtD = sp.csc_matrix(self.D.T @ self.D)
        self._upper = _FixedUpper(self._DtD)
        self.solver = None


    def solve(self, A, c, d0, q, r, v_lim, rate, center=None, radius=None) -> QPResult:
        start = time.perf_counter()
        lo, hi = _bounds(self.shape, v_lim, center, radius)
        h_l, h_u = d0 - rate, d0 + rate
        if self.dense:
            Ad = A.toarray() if sp.issparse(A) else np.asarray(A)
            P = np.asfortranarray(2.0 * (q * Ad.T @ Ad + r * self.D_dense.T @ self.D_dense))
            g = 2.0 * (q * Ad.T @ c - r * self.D_dense.T @ d0)
            self.solver = _piqp_load(self.solver, self.piqp.DenseSolver, P, g, np.asfortranarray(self.D_dense),
                                     h_l, h_u, lo, hi)
        else:
            # condensed with a sparse upper-triangular P (PIQP's sparse interface reads only the
            # upper triangle; a full P, or the lifted form, stalls at the iteration limit)
            A = _as_csr(A)
            P = self._upper.values(2.0 * (q * (A.T @ A) + r * self._DtD), A)
            g = 2.0 * (q * (A.T @ c) - r * (self.D.T @ d0))
            self.solver = _piqp_load(self.solver, self.piqp.SparseSolver, P, g, self.D, h_l, h_u, lo, hi)
        return _piqp_solve(self.solver, start, self.shape.n_vars)


# ---------------------------------------------------------------------------- Clarabel
class ClarabelResidualQP:
    """Clarabel through its own API; handles "box" and "norm" input sets. Small problems use the
    condensed form (better scaled: interior points stop closer to the cones), large ones the
    lifted form."""

    def __init__(self, shape, dense: bool | None = None):
        import clarabel

        self.clarabel, self.shape = clarabel, shape
        self.dense = shape.n_vars <= DENSE_MAX_VARS if dense is None else dense
        self.D = _increment_matrix(shape.n_followers, shape.control_horizon)
        self.D_dense = self.D.toarray()
        self.solver = None
        self.layout: LiftedLayout | None = None
        n = shape.n_vars
        cols, rows = np.triu_indices(n)[::-1]  # column-major upper triangle: (row <= col)
        order = np.lexsort((rows, cols))
        self._triu = (rows[order], cols[order])
        self._triu_indptr = np.searchsorted(cols[order], np.arange(n + 1))

    def _dense_upper(self, P: np.ndarray) -> sp.csc_matrix:
        rows, cols = self._triu
        return sp.csc_matrix((P[rows, cols], rows, self._triu_indptr), shape=P.shape)

    def _structure(self, A, equality_rows: int):
        """Constraint rows after the equality block, as triplets, and the cone list."""
        sh, cl = self.shape, self.clarabel
        n, m = sh.n_vars, equality_rows
        I, Dc = sp.eye(n, format="coo"), self.D.tocoo()
        rows, cols, vals, cones = [], [], [], ([cl.ZeroConeT(m)] if m else [])
        offset = m

        def add(block, sign):
            nonlocal offset
            rows.append(offset + block.row)
            cols.append(block.col)
            vals.append(sign * block.data)
            offset += block.shape[0]

        if sh.input_set == "box":
            for block, sign in ((I, 1.0), (I, -1.0), (Dc, 1.0), (Dc, -1.0)):
                add(block, sign)
            cones.append(cl.NonnegativeConeT(4 * n))
        else:
            if sh.trust_region:
                add(I, 1.0)
                add(I, -1.0)
                cones.append(cl.NonnegativeConeT(2 * n))
            for block in (I, Dc):  # b - A x = (limit, block_kf z - offset_kf) in SOC(3)
                for kf in range(n // 2):
                    sub = block.tocsr()[2 * kf : 2 * kf + 2].tocoo()
                    rows.append(offset + 1 + sub.row)
                    cols.append(sub.col)
                    vals.append(-sub.data)
                    offset += 3
                    cones.append(cl.SecondOrderConeT(3))
        if not m:  # condensed: a constant constraint matrix on z alone
            matrix = _Triplets(rows, cols, vals, (offset, n)).matrix()
            return matrix, cones
        layout = LiftedLayout(sh, A, 0, rows, cols, vals, offset)
        return layout, cones

    def _rhs(self, c, d0, v_lim, rate, center, radius):
        sh = self.shape
        n = sh.n_vars
        if sh.input_set == "box":
            lo, hi = _bounds(sh, v_lim, center, radius)
            return np.concatenate([c, hi, -lo, d0 + rate, rate - d0])
        parts = [c]
        if sh.trust_region:
            parts += [center + radius, radius - center]
        soc_u = np.zeros((n // 2, 3))
        soc_u[:, 0] = v_lim
        soc_du = np.zeros((n // 2, 3))
        soc_du[:, 0] = rate
        soc_du[:, 1:] = -d0.reshape(-1, 2)
        return np.concatenate(parts + [soc_u.ravel(), soc_du.ravel()])

    def _settings(self):
        settings = self.clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
        settings.tol_ktratio = 1e-8
        settings.presolve_enable = False  # keep the structure fixed for in-place updates
        return settings

    def solve(self, A, c, d0, q, r, v_lim, rate, center=None, radius=None) -> QPResult:
        start = time.perf_counter()
        if self.dense:
            Ad = A.toarray() if sp.issparse(A) else np.asarray(A)
            P = self._dense_upper(2.0 * (q * Ad.T @ Ad + r * self.D_dense.T @ self.D_dense))
            g = 2.0 * (q * Ad.T @ c - r * self.D_dense.T @ d0)
            b = self._rhs(np.zeros(0), d0, v_lim, rate, center, radius)
            if self.solver is None:
                self.constraints, self.cones = self._structure(None, 0)
                self.solver = self.clarabel.DefaultSolver(P, g, self.constraints, b, self.cones, self._settings())
            else:
                self.solver.update(P=P, q=g, b=b)
        else:
            A = _as_csr(A)
            P, g = _lifted_cost(self.shape, self.D, q, r, d0)
            b = self._rhs(c, d0, v_lim, rate, center, radius)
            if self.layout is None or not self.layout.same_pattern(A):
                self.layout, self.cones = self._structure(A, self.shape.n_residuals)
                self.solver = self.clarabel.DefaultSolver(P, g, self.layout.update(A), b, self.cones,
                                                          self._settings())
            else:
                self.solver.update(P=P, q=g, A=self.layout.update(A), b=b)
        sol = self.solver.solve()
        wall = time.perf_counter() - start
        name = str(sol.status)
        mapped = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "MaxIterations": "max_iterations",
                  "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible"}.get(name, "solver_error")
        z = np.array(sol.x[: self.shape.n_vars]) if mapped in ("optimal", "optimal_inaccurate",
                                                              "max_iterations") else None
        return QPResult(z, mapped, int(sol.iterations), float(sol.solve_time), "" if mapped == "optimal" else name,
                        wall_time=wall)


# ---------------------------------------------------------------------------- DAQP
_DAQP_STATUS = {1: "optimal", 2: "optimal", -1: "infeasible", -2: "solver_error", -3: "solver_error",
                -4: "max_iterations", -6: "solver_error"}


class DaqpResidualQP:
    """DAQP (dual active-set, dense) on the condensed QP: the fastest route for small MPC QPs,
    exact to rounding where interior-point routes stop at their tolerance."""

    def __init__(self, shape):
        import daqp

        if shape.input_set != "box":
            raise SolverNotFoundError("native-daqp handles input_set 'box' only; use native-clarabel")
        self.daqp, self.shape = daqp, shape
        self.D = np.ascontiguousarray(_increment_matrix(shape.n_followers, shape.control_horizon).toarray())
        self.DtD = self.D.T @ self.D
        self.sense = None  # the last QP's active set: consecutive SCP steps change it little

    def solve(self, A, c, d0, q, r, v_lim, rate, center=None, radius=None) -> QPResult:
        start = time.perf_counter()
        # the condensed Hessian is small and dense; A^T A is formed sparse only for large A
        if sp.issparse(A) and A.shape[0] * A.shape[1] <= DENSE_PRODUCT_MAX:
            A = A.toarray()
        AtA = (A.T @ A).toarray() if sp.issparse(A) else A.T @ A
        H = 2.0 * (q * AtA + r * self.DtD)
        f = 2.0 * (q * (A.T @ c) - r * (self.D.T @ d0))
        lo, hi = _bounds(self.shape, v_lim, center, radius)
        upper, lower = np.concatenate([hi, d0 + rate]), np.concatenate([lo, d0 - rate])
        sense = self.sense if self.sense is not None else np.zeros(len(upper), dtype=np.int32)
        x, _, flag, info = self.daqp.solve(H, f, self.D, upper, lower, sense.copy(), primal_tol=1e-12,
                                           dual_tol=1e-12, iter_limit=2000)
        if int(flag) < 0 and self.sense is not None:  # a stale active set: solve cold
            x, _, flag, info = self.daqp.solve(H, f, self.D, upper, lower, primal_tol=1e-12, dual_tol=1e-12,
                                               iter_limit=2000)
        wall = time.perf_counter() - start
        status = _DAQP_STATUS.get(int(flag), "solver_error")
        if status == "optimal":
            self.sense = (np.abs(np.asarray(info["lam"])) > 0).astype(np.int32)
        z = np.array(x) if status in ("optimal", "max_iterations") else None
        return QPResult(z, status, int(info["iterations"]), float(info["solve_time"]) + float(info["setup_time"]),
                        "" if status == "optimal" else f"exitflag {flag}", wall_time=wall)


# ---------------------------------------------------------------------------- step QPs (P-form)
class PiqpStepQP:
    """The SCP step QP in P-form on PIQP (dense, or sparse with H's fixed upper-triangular pattern
    given by ``pattern = (indices, indptr)``); set up once, updated in place."""

    def __init__(self, shape, pattern=None):
        import piqp

        self.piqp, self.shape, self.pattern = piqp, shape, pattern
        D = _increment_matrix(shape.n_followers, shape.control_horizon)
        self.D = D if pattern is not None else D.toarray()
        self.solver = None

    def solve(self, H, g, lo, hi, dlo, dhi) -> QPResult:
        start = time.perf_counter()
        n = self.shape.n_vars
        P = (sp.csc_matrix((H, *self.pattern), shape=(n, n)) if self.pattern is not None
             else np.asfortranarray(H))
        make = self.piqp.SparseSolver if self.pattern is not None else self.piqp.DenseSolver
        self.solver = _piqp_load(self.solver, make, P, g, self.D, dlo, dhi, lo, hi)
        return _piqp_solve(self.solver, start, self.shape.n_vars)


class DaqpLeastDistanceQP:
    """The step QP as a least-distance problem, ``min ½|w|² + fᵀw`` s.t. ``lower <= A w <= upper``
    (see :func:`relaxmpc.backends.kernels.least_distance`), on a persistent DAQP workspace.

    DAQP works on this form internally; giving it the factorized problem keeps its Hessian
    constant (I), so an update only replaces A, f and the bounds and starts from the previous
    active set."""

    def __init__(self, shape):
        import daqp

        self.daqp, self.n = daqp, shape.n_vars
        self.model = None

    def _setup(self, A, f, upper, lower):
        self.model = self.daqp.Model()
        self.model.setup(np.eye(self.n), f, A, upper, lower)
        self.model.settings = {"primal_tol": 1e-12, "dual_tol": 1e-12, "iter_limit": 2000}

    def solve(self, A, f, upper, lower) -> QPResult:
        if self.model is None:
            self._setup(A, f, upper, lower)
        else:
            self.model.update(A=A, f=f, bupper=upper, blower=lower)
        w, _, flag, info = self.model.solve()
        if flag < 0:  # a stale active set: solve cold
            self._setup(A, f, upper, lower)
            w, _, flag, info = self.model.solve()
        status = _DAQP_STATUS.get(int(flag), "solver_error")
        solve_time = info["solve_time"] + info["setup_time"]
        if status == "optimal":
            return QPResult(w, status, info["iterations"], solve_time, wall_time=solve_time)
        w = w if status == "max_iterations" else None
        return QPResult(w, status, int(info["iterations"]), solve_time, f"exitflag {flag}", wall_time=solve_time)
