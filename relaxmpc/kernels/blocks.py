"""Block-sparse symmetric matrices on the follower graph: the SCP model Hessian of the distance MPC
stored as dense ``b x b`` blocks (``b = 2 Nc``, one block row per follower), a fill-reducing
order of the followers, and compiled Cholesky, solve and product kernels.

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

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .distance import njit


@dataclass(frozen=True)
class BlockLayout:
    """The symbolic structure of one problem shape (see the module docstring).

    ``order[k]`` is the follower eliminated k-th and ``position`` its inverse; ``zindex[k, l]``
    the index in z (step-major: ``j * 2 (N-1) + 2 f + d``) of local variable ``l = 2 j + d`` of
    block k. ``edge_slot[e]`` is the off block of edge e (-1 when an end is the leader).
    ``structural`` marks the off blocks that hold H entries (the rest are fill)."""

    n_followers: int
    block: int
    order: np.ndarray
    position: np.ndarray
    colptr: np.ndarray
    rows: np.ndarray
    slot: np.ndarray
    structural: np.ndarray
    zindex: np.ndarray
    edge_slot: np.ndarray

    @property
    def n(self) -> int:
        return self.n_followers * self.block

    @property
    def full(self) -> np.ndarray:
        """Every block's size (the unreduced system)."""
        return np.full(self.n_followers, self.block, dtype=np.int64)

    @property
    def n_off(self) -> int:
        return int(self.rows.size)

    def to_blocks(self, x: np.ndarray) -> np.ndarray:
        """A z-ordered vector as (F, b) blocks in elimination order."""
        return x[self.zindex]

    def to_z(self, xb: np.ndarray) -> np.ndarray:
        out = np.empty(self.n)
        out[self.zindex] = xb
        return out

    def sparse_upper(self):
        """H's structural upper triangle as CSC in z order (for a sparse QP solver): the pattern
        (indices, indptr) and a gather index into ``concatenate([diag.ravel(), off.ravel()])``."""
        return _sparse_upper(self)


def amd_order(n: int, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Approximate minimum degree order of a graph (QDLDL's AMD on its Laplacian + I)."""
    import qdldl
    import scipy.sparse as sp

    if n <= 2 or not pairs:
        return np.arange(n)
    a = np.array(pairs, dtype=np.int64)
    rows = np.concatenate([a[:, 0], a[:, 1], np.arange(n)])
    cols = np.concatenate([a[:, 1], a[:, 0], np.arange(n)])
    vals = np.concatenate([-np.ones(2 * len(a)), np.full(n, 2.0 * n)])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    _, _, perm = qdldl.Solver(A).factors()
    return np.asarray(perm, dtype=np.int64)


@lru_cache(maxsize=32)
def block_layout(n_robots: int, edges: tuple, control_horizon: int) -> BlockLayout:
    """The layout of the distance MPC's Hessian for one shape (edges as robot pairs, robot 0 the
    leader), with the followers in AMD order and the fill of their elimination."""
    F, Nc = n_robots - 1, control_horizon
    b = 2 * Nc
    width = 2 * F
    pairs = sorted({(min(a, c) - 1, max(a, c) - 1) for a, c in edges if a > 0 and c > 0 and a != c})
    order = amd_order(F, pairs)
    position = np.empty(F, dtype=np.int64)
    position[order] = np.arange(F)
    below: list[set] = [set() for _ in range(F)]  # row positions below each column (with fill)
    for a, c in pairs:
        k, i = sorted((position[a], position[c]))
        below[k].add(i)
    structural_pairs = {(max(position[a], position[c]), min(position[a], position[c])) for a, c in pairs}
    for k in range(F):  # symbolic elimination: the later neighbours of k become a clique
        later = sorted(below[k])
        if later:
            first = later[0]
            below[first].update(later[1:])
    colptr = np.zeros(F + 1, dtype=np.int64)
    rows_list: list[int] = []
    for k in range(F):
        rows_list += sorted(below[k])
        colptr[k + 1] = len(rows_list)
    rows = np.array(rows_list, dtype=np.int64)
    slot = np.full((F, F), -1, dtype=np.int32) if F else np.zeros((0, 0), dtype=np.int32)
    structural = np.zeros(rows.size, dtype=np.bool_)
    for k in range(F):
        for s in range(colptr[k], colptr[k + 1]):
            slot[rows[s], k] = s
            structural[s] = (int(rows[s]), k) in structural_pairs
    zindex = np.empty((F, b), dtype=np.int64)
    for k, f in enumerate(order):
        for j in range(Nc):
            for d in range(2):
                zindex[k, 2 * j + d] = j * width + 2 * f + d
    m = len(edges)
    edge_slot = np.full(m, -1, dtype=np.int64)
    for e, (a, c) in enumerate(edges):
        if a > 0 and c > 0 and a != c:
            pa, pc = position[a - 1], position[c - 1]
            edge_slot[e] = slot[max(pa, pc), min(pa, pc)]
    return BlockLayout(F, b, order, position, colptr, rows, slot, structural, zindex, edge_slot)


def _sparse_upper(lay: BlockLayout):
    """CSC pattern of H's structural upper triangle in z order and a gather index into
    ``concatenate([diag.ravel(), off.ravel()])``."""
    F, b = lay.n_followers, lay.block
    entries_r, entries_c, source = [], [], []
    zi = lay.zindex
    base_off = F * b * b
    li, lj = np.meshgrid(np.arange(b), np.arange(b), indexing="ij")
    for k in range(F):
        rr, cc = zi[k][li], zi[k][lj]
        keep = rr <= cc
        entries_r.append(rr[keep]), entries_c.append(cc[keep])
        source.append((k * b * b + li * b + lj)[keep])
    for k in range(F):
        for s in range(lay.colptr[k], lay.colptr[k + 1]):
            if not lay.structural[s]:
                continue
            i = lay.rows[s]
            rr, cc = zi[i][li], zi[k][lj]  # block (i, k): rows of follower i, columns of k
            src = base_off + s * b * b + li * b + lj
            up = rr <= cc
            entries_r += [rr[up], cc[~up]]
            entries_c += [cc[up], rr[~up]]
            source += [src[up], src[~up]]
    r = np.concatenate(entries_r)
    c = np.concatenate(entries_c)
    src = np.concatenate(source)
    order = np.lexsort((r, c))
    r, c, src = r[order], c[order], src[order]
    indptr = np.zeros(lay.n + 1, dtype=np.int64)
    np.add.at(indptr, c + 1, 1)
    indptr = np.cumsum(indptr)
    return (r.astype(np.int64), indptr), src


# ------------------------------------------------------------------------ compiled kernels
@njit(cache=True, fastmath=False)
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


@njit(cache=True, fastmath=True)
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


@njit(cache=True)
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


@njit(cache=True)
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


def warm_up() -> None:
    """Compile (or load) the kernels on a two-follower example."""
    lay = block_layout(3, ((0, 1), (0, 2), (1, 2)), 1)
    b = lay.block
    diag = np.tile(np.eye(b) * 4.0, (2, 1, 1))
    off = np.zeros((lay.n_off, b, b))
    x = np.ones((2, b))
    out = np.empty_like(x)
    product(diag, off, lay.colptr, lay.rows, lay.structural, x, out)
    cholesky(diag, off, lay.colptr, lay.rows, lay.slot, lay.full)
    solve(diag, off, lay.colptr, lay.rows, lay.full, x)
