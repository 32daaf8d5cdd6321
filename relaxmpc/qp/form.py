"""The one QP form every route takes: the SCP step QP (and the exact QP of a convex problem) with
its Hessian in block storage on the follower layout (``relaxmpc.evaluation.layout``)::

    minimize    ½ δᵀHδ + gᵀδ  [+ Σ_r (μ_r s_r + ½ ε_r s_r²)]
    subject to  lo <= δ <= hi                     (input limits ∩ trust region)
                dlo <= Dδ <= dhi                  (rate rows; D the increment operator)
                Cδ <= u         (hard rows), or   Cδ - s <= u,  s >= 0   (soft rows)
                ||M_c δ + e_c|| <= ρ_c            (2-row cones: the "norm" input set)

Soft rows are the linearized constraints of an SCP step with the exact (l1) penalty μ_r = μ of
:mod:`relaxmpc.solvers.step`, then the pieces ``±(r + Jδ)`` of any l1 cost term with its weight as
μ_r (``cost_weights``), each with a slack curvature ``ε_r = 1e-8 max(1, μ_r)`` that keeps the
problem strictly convex (every route solves this same QP). Library routes read it through
:meth:`~relaxmpc.qp.StepQP.library_form` or :meth:`~relaxmpc.qp.StepQP.sparse_form` (with the slack
columns); the block routes
use the blocks directly. Infinite bounds are allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

SLACK_CURVATURE = 1e-8


@dataclass
class BlockMatrix:
    """A symmetric matrix in block storage (``diag (F, b, b)``, ``off (n_off, b, b)``) on a
    ``relaxmpc.evaluation.layout.BlockLayout``."""

    layout: object
    diag: np.ndarray
    off: np.ndarray

    @classmethod
    def zeros(cls, layout) -> BlockMatrix:
        """The zero matrix of a layout."""
        b = layout.block
        return cls(layout, np.zeros((layout.n_followers, b, b)), np.zeros((layout.n_off, b, b)))

    @classmethod
    def identity(cls, layout, scale: float = 1.0) -> BlockMatrix:
        """``scale * I``."""
        out = cls.zeros(layout)
        out.diag[:] = scale * np.eye(layout.block)
        return out

    @property
    def n(self) -> int:
        """The matrix's size."""
        return self.layout.n

    def sparse_upper(self) -> sp.csc_matrix:
        """The upper triangle as CSC in z order (the structural pattern, fixed per layout)."""
        (indices, indptr), gather = _pattern(self.layout)
        data = np.concatenate([self.diag.reshape(-1), self.off.reshape(-1)])[gather]
        return sp.csc_matrix((data, indices, indptr), shape=(self.n, self.n))

    def sparse(self) -> sp.csc_matrix:
        """The full symmetric matrix as CSC (its pattern kept per layout: one gather per call)."""
        (indices, indptr), gather = _full_pattern(self.layout)
        data = np.concatenate([self.diag.reshape(-1), self.off.reshape(-1)])[gather]
        return sp.csc_matrix((data, indices, indptr), shape=(self.n, self.n))

    def dense(self) -> np.ndarray:
        """The full matrix as a dense array (z order)."""
        return self.sparse().toarray()

    def product(self, x: np.ndarray) -> np.ndarray:
        """``H @ x`` (z order)."""
        from ..kernels import blocks

        lay = self.layout
        out = np.empty((lay.n_followers, lay.block))
        blocks.product(self.diag, self.off, lay.colptr, lay.rows, lay.structural, lay.to_blocks(x), out)
        return lay.to_z(out)


_PATTERNS: dict = {}
_FULL_PATTERNS: dict = {}


def _full_pattern(layout):
    """The full symmetric pattern of a layout's matrices: ``((indices, indptr), gather)`` as in
    :func:`_pattern`, mirrored below the diagonal."""
    key = id(layout)
    hit = _FULL_PATTERNS.get(key)
    if hit is None or hit[0] is not layout:
        if len(_FULL_PATTERNS) > 64:
            _FULL_PATTERNS.clear()
        (indices, indptr), gather = _pattern(layout)
        n = layout.n
        cols = np.repeat(np.arange(n), np.diff(indptr))
        below = indices != cols
        rows_all = np.concatenate([indices, cols[below]])
        cols_all = np.concatenate([cols, indices[below]])
        gather_all = np.concatenate([gather, gather[below]])
        order = np.lexsort((rows_all, cols_all))  # CSC: by column, then row
        full_indptr = np.concatenate([[0], np.cumsum(np.bincount(cols_all, minlength=n))])
        hit = (layout, ((rows_all[order].astype(indices.dtype), full_indptr.astype(indptr.dtype)),
                        gather_all[order]))
        _FULL_PATTERNS[key] = hit
    return hit[1]


def _pattern(layout):
    key = id(layout)
    hit = _PATTERNS.get(key)
    if hit is None or hit[0] is not layout:
        if len(_PATTERNS) > 64:
            _PATTERNS.clear()
        hit = (layout, layout.sparse_upper())
        _PATTERNS[key] = hit
    return hit[1]


_INCREMENTS: dict = {}


def _increment_matrix(n: int, width: int) -> sp.csr_matrix:
    """D (``(Dx)_i = x_i - x_{i-width}``) as CSR, kept per size (do not modify)."""
    key = (n, width)
    D = _INCREMENTS.get(key)
    if D is None:
        if len(_INCREMENTS) > 64:
            _INCREMENTS.clear()
        D = sp.csr_matrix(sp.eye(n, format="csr") - sp.eye(n, k=-width, format="csr"))
        _INCREMENTS[key] = D
    return D


@dataclass
class StepQP:
    """A QP in the form of the module docstring.

    Attributes
    ----------
    H : BlockMatrix
    g : (n,) gradient.
    lo : array, shape (n,)
        Lower bounds of δ.
    hi : array, shape (n,)
        Upper bounds of δ.
    dlo : array, shape (n,), or None
        Lower bounds of the rate rows ``Dδ`` (None: no rate rows).
    dhi : array, shape (n,), or None
        Upper bounds of the rate rows ``Dδ``.
    width : the stride of D (``F nu``: each input's previous step is ``width`` entries back).
    rows : CSR (m, n) or None; upper : (m,).
    soft : whether the rows carry slacks with the penalty ``penalty`` (else hard rows).
    penalty : μ (soft rows).
    cones : ``(M, e, rho)``, M of shape ``(2c, n)``, or None.
    origin : (m,) int, optional
        Each row's index among all the problem's rows before screening (warm starts across QPs).
    factor : ``(diag, off)``, optional
        H's block Cholesky factor when the caller has it (the SCP model's definiteness test
        computed it): block routes then do not factor H again.
    cost_weights : array, optional
        The slack costs of the last rows when they are an l1 cost term's pieces (soft rows that are
        a cost, not a constraint: never meant to hold hard); the other rows' slacks cost μ.
    """

    H: BlockMatrix
    g: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    dlo: np.ndarray | None
    dhi: np.ndarray | None
    width: int
    rows: sp.csr_matrix | None = None
    upper: np.ndarray | None = None
    soft: bool = False
    penalty: float = 0.0
    cones: tuple | None = None
    origin: np.ndarray | None = None
    factor: tuple | None = None
    cost_weights: np.ndarray | None = None

    @property
    def n(self) -> int:
        """The number of step variables δ (slacks not counted)."""
        return self.g.size

    @property
    def n_rows(self) -> int:
        """The number of general rows."""
        return 0 if self.rows is None else self.rows.shape[0]

    @property
    def cost_rows(self) -> int:
        """How many of the last rows are l1 cost rows (see ``cost_weights``)."""
        return 0 if self.cost_weights is None else int(self.cost_weights.size)

    def row_penalties(self) -> np.ndarray:
        """Each soft row's slack cost: μ, and the l1 weights for the cost rows."""
        m = self.n_rows
        out = np.full(m, float(self.penalty))
        if self.cost_rows:
            out[m - self.cost_rows:] = self.cost_weights
        return out

    @property
    def slack_curvature(self) -> float:
        """ε of the constraint rows' slack cost."""
        return SLACK_CURVATURE * max(1.0, self.penalty)

    def slack_curvatures(self) -> np.ndarray:
        """ε of each soft row's slack: relative to its own slack cost (μ, or an l1 weight)."""
        return SLACK_CURVATURE * np.maximum(1.0, self.row_penalties())

    def slack_cost(self, s: np.ndarray, curvature: bool = False) -> float:
        """``Σ_r μ_r s_r`` of the soft rows' slacks ``s >= 0`` (with ``curvature``, plus
        ``½ Σ_r ε_r s_r²``); without cost rows as ``μ Σ s``, the same rounding as a scalar penalty."""
        if self.cost_rows:
            value = float(self.row_penalties() @ s)
            return value + (0.5 * float(self.slack_curvatures() @ (s * s)) if curvature else 0.0)
        value = float(self.penalty * s.sum())
        return value + (0.5 * self.slack_curvature * float(s @ s) if curvature else 0.0)

    # ---------------------------------------------------------------- evaluation
    def increments(self, x: np.ndarray) -> np.ndarray:
        """``D x``."""
        out = np.array(x[: self.n], dtype=float)
        out[self.width:] -= x[: self.n - self.width]
        return out

    def objective(self, x: np.ndarray) -> float:
        """The QP's objective at δ = ``x`` (slacks at their optimal values for soft rows)."""
        x = np.asarray(x, dtype=float)[: self.n]
        value = float(self.g @ x + 0.5 * x @ self.H.product(x))
        if self.n_rows and self.soft:
            value += self.slack_cost(np.maximum(0.0, self.rows @ x - self.upper), curvature=True)
        return value

    def violation(self, x: np.ndarray) -> float:
        """Largest violation of the hard constraints at δ = ``x`` (soft rows excluded)."""
        x = np.asarray(x, dtype=float)[: self.n]
        worst = max(0.0, float(np.max(x - self.hi, initial=0.0)), float(np.max(self.lo - x, initial=0.0)))
        if self.dlo is not None:
            d = self.increments(x)
            worst = max(worst, float(np.max(d - self.dhi, initial=0.0)), float(np.max(self.dlo - d, initial=0.0)))
        if self.n_rows and not self.soft:
            worst = max(worst, float(np.max(self.rows @ x - self.upper, initial=0.0)))
        if self.cones is not None:
            M, e, rho = self.cones
            v = (M @ x + e).reshape(-1, 2)
            worst = max(worst, float(np.max(np.linalg.norm(v, axis=1) - rho, initial=0.0)))
        return worst

    # ---------------------------------------------------------------- library forms
    def increment_matrix(self) -> sp.csr_matrix:
        """D as CSR (n x n)."""
        return _increment_matrix(self.n, self.width).copy()

    def library_form(self, dense: bool = False) -> QP:
        """The QP over ``x = (δ, s)`` (slack variables for soft rows) as a :class:`QP`, dense or
        sparse, for the library routes; its first ``n`` entries are δ."""
        f = self.sparse_form()
        P, A = f["P"], f["A"]
        if dense:
            P, A = P.toarray(), A.toarray()
        return QP(P, f["q"], f["lb"], f["ub"], A if A.shape[0] else None, f["l"] if A.shape[0] else None,
                  f["u"] if A.shape[0] else None, f["cones"], None)

    def sparse_form(self) -> dict:
        """The QP over ``x = (δ, s)`` for sparse solvers: ``P`` (full CSC), ``q``, ``A`` (CSC),
        ``l``, ``u`` (rows: rate rows, then general rows), ``lb``, ``ub``, ``cones`` (over x),
        ``n`` (δ's size)."""
        n, m = self.n, self.n_rows
        slacks = m if self.soft else 0
        q = self.g
        # every matrix assembled once from triplets (a stack of SciPy operations cost ~1 ms per
        # QP here, more than the solve on small problems)
        P = self.H.sparse()
        if slacks:
            eps = self.slack_curvatures()
            P = sp.csc_matrix((np.concatenate([P.data, eps]),
                               np.concatenate([P.indices, np.arange(n, n + slacks, dtype=P.indices.dtype)]),
                               np.concatenate([P.indptr, P.indptr[-1] + np.arange(1, slacks + 1,
                                                                                  dtype=P.indptr.dtype)])),
                              shape=(n + slacks, n + slacks))
            q = np.concatenate([q, self.row_penalties()])
        r_parts, c_parts, v_parts, lows, ups = [], [], [], [], []
        offset = 0
        if self.dlo is not None:
            D = _increment_matrix(n, self.width).tocoo()
            r_parts.append(D.row)
            c_parts.append(D.col)
            v_parts.append(D.data)
            lows.append(self.dlo)
            ups.append(self.dhi)
            offset = n
        if m:
            R = sp.coo_matrix(self.rows)
            r_parts.append(R.row + offset)
            c_parts.append(R.col)
            v_parts.append(R.data)
            lows.append(np.full(m, -np.inf))
            ups.append(self.upper)
            if slacks:
                r_parts.append(offset + np.arange(m))
                c_parts.append(n + np.arange(m))
                v_parts.append(-np.ones(m))
        n_a = offset + m
        cat = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)  # noqa: E731
        A = sp.csc_matrix((cat(v_parts, float), (cat(r_parts, np.int64), cat(c_parts, np.int64))),
                          shape=(n_a, n + slacks))
        lb, ub = self.lo, self.hi
        if slacks:
            lb = np.concatenate([lb, np.zeros(slacks)])
            ub = np.concatenate([ub, np.full(slacks, np.inf)])
        cones = None
        if self.cones is not None:
            M, e, rho = self.cones
            M = sp.csr_matrix(M)
            if slacks:
                M = sp.hstack([M, sp.csr_matrix((M.shape[0], slacks))], format="csr")
            cones = (M, e, rho)
        return dict(P=sp.csc_matrix(P), q=np.asarray(q, dtype=float), A=sp.csc_matrix(A),
                    l=np.concatenate(lows) if lows else np.zeros(0), u=np.concatenate(ups) if ups else np.zeros(0),
                    lb=np.asarray(lb, dtype=float), ub=np.asarray(ub, dtype=float), cones=cones, n=n)


@dataclass
class QP:
    """A convex QP in the form of the module docstring.

    ``P`` is the full symmetric Hessian (dense array or sparse matrix); ``A`` dense or sparse
    (or None); ``cones`` is ``(M, e, rho)`` with M of shape ``(2c, n)``, or None; ``factor`` an
    optional ``(F, f)`` with ``P = 2 FᵀF`` and ``q = 2 Fᵀf`` (a least-squares objective, which
    the CVXPY route then states as it is). Infinite bounds are allowed.
    """

    P: Any
    q: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    A: Any = None
    l: np.ndarray | None = None  # noqa: E741
    u: np.ndarray | None = None
    cones: tuple | None = None
    factor: tuple | None = None

    @property
    def n(self) -> int:
        """The number of variables."""
        return len(self.q)

    @property
    def m(self) -> int:
        """The number of linear constraint rows."""
        return 0 if self.A is None else self.A.shape[0]

    @property
    def n_cones(self) -> int:
        """The number of second-order cones."""
        return 0 if self.cones is None else len(self.cones[2])

    def signature(self) -> tuple:
        """What fixes a compiled problem: sizes, which bounds are finite, sparsity kind."""
        return (self.n, self.m, self.n_cones, None if self.factor is None else self.factor[0].shape[0],
                np.isfinite(self.lb).tobytes(), np.isfinite(self.ub).tobytes(),
                b"" if self.l is None else np.isfinite(self.l).tobytes(),
                b"" if self.u is None else np.isfinite(self.u).tobytes(), sp.issparse(self.P))

    def violation(self, x: np.ndarray) -> float:
        """Largest violation of the constraints at x (relative to the bounds' scale)."""
        worst = max(0.0, float(np.max(x - self.ub, initial=0.0)), float(np.max(self.lb - x, initial=0.0)))
        if self.A is not None:
            Ax = self.A @ x
            worst = max(worst, float(np.max(Ax - self.u, initial=0.0)), float(np.max(self.l - Ax, initial=0.0)))
        if self.cones is not None:
            M, e, rho = self.cones
            v = (M @ x + e).reshape(-1, 2)
            worst = max(worst, float(np.max(np.linalg.norm(v, axis=1) - rho, initial=0.0)))
        return worst


@dataclass
class QPResult:
    """What a route returns: the step (None on failure) and its statistics; ``route`` names the
    route that solved it (a chain reports the member that did)."""

    z: np.ndarray | None
    status: str
    iterations: int
    solve_time: float
    message: str = ""
    wall_time: float = 0.0
    route: str = ""

    @property
    def success(self) -> bool:
        """Whether the route returned a solution it calls optimal (possibly inaccurate)."""
        return self.z is not None and self.status in ("optimal", "optimal_inaccurate")


def dense(matrix) -> np.ndarray:
    """A sparse or dense matrix as a dense float array."""
    return matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype=float)


def as_library_qp(qp, dense_form: bool = False) -> tuple[QP, int]:
    """A :class:`StepQP` (or an already general :class:`QP`) as a :class:`QP`, and the number of
    its leading entries that are δ."""
    if isinstance(qp, StepQP):
        return qp.library_form(dense=dense_form), qp.n
    return qp, qp.n


class quiet_native_output:
    """Silence what a native library prints to the process's stdout and stderr file descriptors
    (OSQP 1.x prints "Polishing not needed ..." even when not verbose), for the duration of a
    call; Python's own streams are flushed first and restored after."""

    def __enter__(self):
        import os
        import sys

        self._saved = []
        try:
            sys.stdout.flush()
            sys.stderr.flush()
            null = os.open(os.devnull, os.O_WRONLY)
            for fd in (1, 2):
                self._saved.append((fd, os.dup(fd)))
                os.dup2(null, fd)
            os.close(null)
        except OSError:  # no real file descriptors (an embedded interpreter): nothing to silence
            self.__exit__(None, None, None)
        return self

    def __exit__(self, *exc):
        import os

        for fd, saved in self._saved:
            os.dup2(saved, fd)
            os.close(saved)
        self._saved = []
        return False
