"""Compiled kernels on block-sparse symmetric matrices (:mod:`relaxmpc.evaluation.layout`): the
SCP model Hessian stored as dense ``b x b`` blocks (one block row per follower), its Cholesky
factorization, solves and products.

Two followers are coupled only through an edge of the formation graph, so H has a dense block
for each follower and for each follower-follower edge. The followers are eliminated in the
approximate-minimum-degree order of that graph (QDLDL's AMD, computed once per shape), and the
symbolic factorization adds the fill blocks. The numeric factorization is a right-looking block
Cholesky: each step factors one diagonal block, scales its column and updates the pairs of blocks
below it, all with dense ``b x b`` loops. It reports a failed pivot, so it is also the
positive-definiteness test of the SCP model.

Why not QDLDL itself: it factors the same pattern in about the same time (a scalar up-looking
LDLᵀ), but its Python interface needs a new SciPy matrix per call, copies the factor out to show
the pivots' signs, and cannot be called from the compiled active-set loop. Measured on the
transient family's model Hessians (the README's performance section): the block kernel is
1.3-2.2x faster than ``qdldl.Solver.update`` and 3-8x faster than the band Cholesky it replaced
at N >= 50.

Storage: ``diag[k]`` is the (full, symmetric) diagonal block of the follower eliminated k-th;
``off[s]`` the block (i, k), i > k in elimination positions, for ``s`` in
``colptr[k]:colptr[k + 1]`` with ``rows[s] = i``; ``slot[i, k]`` finds it. Blocks of the
structural pattern (edges) come first in each column's list only by position; fill blocks are
zero in H.
"""

from __future__ import annotations

import numpy as np

from .jit import njit


# ------------------------------------------------------------------------ compiled kernels
@njit(fastmath=False)
def _chol_block(A, b, infinite_pivots):
    """In-place lower Cholesky of a b x b block (upper part left as is); False if not PD (with
    ``infinite_pivots``, a non-positive pivot is replaced by 1e64 instead)."""
    for j in range(b):
        s = A[j, j]
        for k in range(j):
            s -= A[j, k] * A[j, k]
        if not np.isfinite(s):
            return False
        if not s > 0.0:
            if not infinite_pivots:
                return False
            s = 1e128
        d = np.sqrt(s)
        A[j, j] = d
        inv = 1.0 / d
        for i in range(j + 1, b):
            t = A[i, j]
            for k in range(j):
                t -= A[i, k] * A[j, k]
            A[i, j] = t * inv
    return True


@njit(fastmath=True)
def cholesky(diag, off, colptr, rows, slot, size, infinite_pivots=False):
    """In-place block Cholesky ``H = L Lᵀ`` (``diag`` full blocks -> lower factors, ``off`` ->
    L's off blocks; fill blocks must be zero on entry). Block k uses its leading ``size[k]``
    variables (a reduced system; the rest are ignored). False when H is not positive definite
    (``infinite_pivots``: an interior-point normal matrix, whose pivots lost to cancellation are
    made 1e64 so that the step leaves that direction alone)."""
    F = diag.shape[0]
    Linv = np.zeros((diag.shape[1], diag.shape[1]))
    row = np.empty(diag.shape[1])
    for k in range(F):
        Lkk = diag[k]
        mk = size[k]
        if not _chol_block(Lkk, mk, infinite_pivots):
            return False
        # column k: X = A Lkk⁻ᵀ, with Lkk⁻¹ formed once (independent dot products per entry,
        # not a chain of substitutions)
        if colptr[k + 1] > colptr[k]:
            for j in range(mk):
                for c in range(j + 1):
                    t = 1.0 if c == j else 0.0
                    for q in range(c, j):
                        t -= Lkk[j, q] * Linv[q, c]
                    Linv[j, c] = t / Lkk[j, j]
        for s in range(colptr[k], colptr[k + 1]):
            B = off[s]
            for r in range(size[rows[s]]):
                for j in range(mk):
                    row[j] = B[r, j]
                for j in range(mk):
                    t = 0.0
                    for q in range(j + 1):
                        t += row[q] * Linv[j, q]
                    B[r, j] = t
        # Schur update of the blocks below: T -= B1 B2ᵀ
        for s1 in range(colptr[k], colptr[k + 1]):
            i1 = rows[s1]
            B1 = off[s1]
            m1 = size[i1]
            for s2 in range(colptr[k], s1 + 1):
                i2 = rows[s2]
                B2 = off[s2]
                m2 = size[i2]
                if i1 == i2:
                    T = diag[i1]
                else:
                    T = off[slot[i1, i2]]
                for r in range(m1):
                    for c in range(m2):
                        t = 0.0
                        for q in range(mk):
                            t += B1[r, q] * B2[c, q]
                        T[r, c] -= t
    return True


@njit
def solve(diag, off, colptr, rows, size, x):
    """Solve ``L Lᵀ y = x`` in place (factors from :func:`cholesky` with the same ``size``; x as
    (F, b) blocks, entries beyond ``size[k]`` untouched)."""
    F = diag.shape[0]
    for k in range(F):  # L y = x
        Lkk = diag[k]
        xk = x[k]
        mk = size[k]
        for j in range(mk):
            t = xk[j]
            for q in range(j):
                t -= Lkk[j, q] * xk[q]
            xk[j] = t / Lkk[j, j]
        for s in range(colptr[k], colptr[k + 1]):
            B = off[s]
            xi = x[rows[s]]
            for r in range(size[rows[s]]):
                t = 0.0
                for q in range(mk):
                    t += B[r, q] * xk[q]
                xi[r] -= t
    for k in range(F - 1, -1, -1):  # Lᵀ y = x
        Lkk = diag[k]
        xk = x[k]
        mk = size[k]
        for s in range(colptr[k], colptr[k + 1]):
            B = off[s]
            xi = x[rows[s]]
            for q in range(mk):
                t = 0.0
                for r in range(size[rows[s]]):
                    t += B[r, q] * xi[r]
                xk[q] -= t
        for j in range(mk - 1, -1, -1):
            t = xk[j]
            for q in range(j + 1, mk):
                t -= Lkk[q, j] * xk[q]
            xk[j] = t / Lkk[j, j]


@njit
def product(diag, off, colptr, rows, structural, x, out):
    """``out = H x`` (x, out as (F, b) blocks; only the structural off blocks are read)."""
    F = diag.shape[0]
    b = diag.shape[1]
    for k in range(F):
        D = diag[k]
        for r in range(b):
            t = 0.0
            for c in range(b):
                t += D[r, c] * x[k, c]
            out[k, r] = t
    for k in range(F):
        for s in range(colptr[k], colptr[k + 1]):
            if not structural[s]:
                continue
            B = off[s]
            i = rows[s]
            for r in range(b):
                t = 0.0
                for c in range(b):
                    t += B[r, c] * x[k, c]
                out[i, r] += t
            for c in range(b):
                t = 0.0
                for r in range(b):
                    t += B[r, c] * x[i, r]
                out[k, c] += t
