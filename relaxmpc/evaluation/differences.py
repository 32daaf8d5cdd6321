"""A user least-squares term's residual curvature ``Σ_i r_i ∇²r_i`` in the positions by colored
finite differences, for a term that gives its residuals and Jacobian but not its curvature.

The curvature's pattern follows from the Jacobian's: residual ``i`` reaches only the product of
the positions its Jacobian row touches, so the follower-position coordinates split into
connected blocks (a bearing residual on the edge from the leader to follower b: one 2 × 2 block
of b's position per step), and no entry of the curvature joins two blocks. Coordinates of
different blocks share a perturbation (the j-th coordinate of every block moves at once), so the
number of extra calls depends on the largest block, not on the fleet:

* blocks of up to :data:`BY_RESIDUALS` coordinates: central second differences of the residuals
  along each coordinate and each pair (six residual calls for 2 × 2 blocks; residuals cost less
  than a Jacobian in user code, the bench's sparse Jacobian about ten times as much);
* larger blocks, up to :data:`MAX_BLOCK` coordinates: forward differences of the Jacobian,
  ``(J(P + Δ) - J(P))ᵀ r / h``, one call per coordinate of the largest block.

Each block is made symmetric and projected onto the positive semidefinite cone (its eigenvalues
clipped at zero), which the SCP model adds to the Gauss-Newton one, as rows whose Gram matrix it
is. A term whose blocks are larger than :data:`MAX_BLOCK` coordinates (residuals coupling many
followers, or one follower across the horizon), whose Jacobian has a states or inputs part, or
whose differences are not finite keeps the Gauss-Newton model in that term; so does one whose
``curvature`` returns 0 (no curvature) or gives its own.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..kernels import evaluate as K
from ..modelling.models import Trajectory

FD_STEP = float(np.sqrt(np.finfo(float).eps))  # relative step of the Jacobian's forward differences
SECOND_STEP = float(np.finfo(float).eps ** 0.25)  # relative step of the residuals' central second differences
BY_RESIDUALS = 2  # blocks of up to this many coordinates: second differences of the residuals
MAX_BLOCK = 12  # largest block (position coordinates) whose curvature is formed by differences


def _nonzero(part) -> bool:
    if part is None:
        return False
    if sp.issparse(part):
        return part.nnz > 0 and bool(np.any(part.data))
    return bool(np.any(np.asarray(part)))


def _in_positions(jac) -> bool:
    """Whether a :class:`~relaxmpc.TermJacobian` has a positions part and no nonzero states or
    inputs part (the differences move the positions alone)."""
    return jac.positions is not None and not _nonzero(jac.states) and not _nonzero(jac.inputs)


def positions_only(jac):
    """The positions part of a :class:`~relaxmpc.TermJacobian` as canonical CSR (sorted, no
    duplicates: equal patterns compare equal), or None unless it is in the positions alone."""
    if not _in_positions(jac):
        return None
    J = jac.positions
    if sp.isspmatrix_csr(J) and J.dtype == np.float64 and J.has_canonical_format:
        return J
    J = sp.csr_matrix(J, dtype=float, copy=True)
    J.sum_duplicates()
    return J


def transpose_times(J, r: np.ndarray) -> np.ndarray:
    """``Jᵀ r`` without forming the transpose (SciPy's costs more than the product here)."""
    if sp.issparse(J):
        J = J if sp.isspmatrix_csr(J) else sp.csr_matrix(J)
        return np.bincount(J.indices, weights=J.data * np.repeat(r, np.diff(J.indptr)), minlength=J.shape[1])
    return np.asarray(J, dtype=float).T @ r


@dataclasses.dataclass(frozen=True)
class Blocks:
    """The connected blocks of a Jacobian pattern's follower-position coordinates.

    ``members[q, a]`` is the a-th coordinate of block q (-1 past its ``size[q]``); coordinate
    ``members[q, a]`` moves in perturbation ``a``; residual ``rows[i]`` belongs to block
    ``row_block[i]``; ``indptr``, ``indices``: the pattern of the curvature rows (row ``(q, j)``
    on block q's coordinates)."""

    members: np.ndarray  # (n_blocks, n_colors) int64, -1 padded
    size: np.ndarray  # (n_blocks,) int64
    rows: np.ndarray  # residuals in some block
    row_block: np.ndarray  # their blocks
    indptr: np.ndarray
    indices: np.ndarray
    pattern: tuple  # the Jacobian pattern (indptr, indices) the blocks were found for

    @property
    def n_colors(self) -> int:
        """Perturbations per difference: the largest block's coordinates."""
        return self.members.shape[1]

    def same_pattern(self, J: sp.csr_matrix) -> bool:
        """Whether J (canonical CSR) has the pattern the blocks were found for."""
        return np.array_equal(J.indptr, self.pattern[0]) and np.array_equal(J.indices, self.pattern[1])


def blocks_of(J: sp.csr_matrix, n_robots: int) -> Blocks | None:
    """The blocks of J's pattern (the leader's columns dropped: its motion is data), or None when
    one has more than :data:`MAX_BLOCK` coordinates."""
    n = J.shape[1]
    robot = (np.arange(n) // 2) % n_robots
    columns = np.flatnonzero(robot != 0) if n_robots > 1 else np.arange(n)
    B = sp.csr_matrix((np.ones(J.nnz), J.indices, J.indptr), shape=J.shape)[:, columns]
    S = (B.T @ B).tocsr()
    used = np.flatnonzero(np.diff(S.indptr) > 0)
    pattern = (J.indptr.copy(), J.indices.copy())
    if used.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Blocks(np.zeros((0, 0), dtype=np.int64), empty, empty, empty, np.zeros(1, dtype=np.int64), empty,
                      pattern)
    S = S[used][:, used]
    count, label = connected_components(S, directed=False)
    size = np.bincount(label, minlength=count)
    if size.max() > MAX_BLOCK:
        return None
    order = np.argsort(label, kind="stable")
    start = np.concatenate([[0], np.cumsum(size)[:-1]])
    rank = np.empty_like(label)
    rank[order] = np.arange(label.size) - start[label[order]]
    c = int(size.max())
    members = np.full((count, c), -1, dtype=np.int64)
    members[label, rank] = columns[used]
    column_block = np.full(columns.size, -1, dtype=np.int64)
    column_block[used] = label
    touches = np.flatnonzero(np.diff(B.indptr) > 0)
    row_block = column_block[B.indices[B.indptr[:-1][touches]]]
    valid = members >= 0
    indptr = np.zeros(members.size + 1, dtype=np.int64)
    np.cumsum(np.repeat(size, c), out=indptr[1:])
    indices = np.broadcast_to(members[:, None, :], (count, c, c))[np.broadcast_to(valid[:, None, :], (count, c, c))]
    return Blocks(members, size.astype(np.int64), touches, row_block, indptr, indices, pattern)


class Rows(NamedTuple):
    """Rows in compressed sparse row form (what :func:`curvature_rows` gives; the compiled
    position blocks read them as they are, the chained model stacks them under the Jacobian)."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    shape: tuple


def _moved(trajectory, flat: np.ndarray, shape):
    """The trajectory with its positions moved (a Jacobian in the positions alone: the residuals
    read nothing else)."""
    return Trajectory(trajectory.inputs, trajectory.increments, trajectory.states, flat.reshape(shape),
                      trajectory.problem)


def _by_jacobian(term, trajectory, r, J, blocks, flat, valid):
    """``C[q, j, a]``: forward differences of ``Jᵀr`` (one Jacobian call per coordinate of a block)."""
    M = blocks.members
    h = np.ones(M.shape)
    h[valid] = FD_STEP * np.maximum(1.0, np.abs(flat[M[valid]]))
    g0 = transpose_times(J, r)
    V = np.zeros((blocks.n_colors, flat.size + 1))  # the last column: the padding's zero
    for a in range(blocks.n_colors):
        moved = flat.copy()
        rows = valid[:, a]
        moved[M[rows, a]] += h[rows, a]
        jac = term.jacobian(_moved(trajectory, moved, trajectory.positions.shape))
        if not _in_positions(jac) or jac.positions.shape != J.shape:
            return None
        V[a, :-1] = transpose_times(jac.positions, r) - g0
    index = np.where(valid, M, flat.size)
    # C[q, j, a] = d(Jᵀr)[M[q, j]] / dP[M[q, a]]
    return V[np.arange(blocks.n_colors)[None, None, :], index[:, :, None]] / h[:, None, :]


def _by_residuals(term, trajectory, r, blocks, flat, valid):
    """``C[q, a, b]``: central second differences of the residuals along each coordinate and
    each pair of coordinates of a block (``c(c + 1)`` residual calls for blocks of c)."""
    M = blocks.members
    c, n_blocks = blocks.n_colors, M.shape[0]
    step = SECOND_STEP * np.maximum(1.0, np.abs(flat))
    h = np.where(valid, step[np.maximum(M, 0)], 1.0)
    moves = [M[valid[:, a], a] for a in range(c)]
    weight = r[blocks.rows]
    shape = trajectory.positions.shape

    def weighted(directions):
        u = np.zeros(flat.size)
        for a in directions:
            u[moves[a]] += step[moves[a]]
        plus = np.asarray(term.residuals(_moved(trajectory, flat + u, shape)), dtype=float).reshape(-1)
        minus = np.asarray(term.residuals(_moved(trajectory, flat - u, shape)), dtype=float).reshape(-1)
        second = (plus - 2.0 * r + minus)[blocks.rows]  # uᵀ∇²r_i u per residual
        return np.bincount(blocks.row_block, weights=weight * second, minlength=n_blocks)

    W = [weighted((a,)) for a in range(c)]
    C = np.empty((n_blocks, c, c))
    for a in range(c):
        C[:, a, a] = W[a] / h[:, a] ** 2
        for b in range(a):
            C[:, a, b] = C[:, b, a] = (weighted((a, b)) - W[a] - W[b]) / (2.0 * h[:, a] * h[:, b])
    return C


def curvature_rows(term, trajectory, r: np.ndarray, J: sp.csr_matrix, blocks: Blocks):
    """Rows F (:class:`Rows`, the Jacobian's columns) with ``FᵀF`` the positive semidefinite part of
    ``Σ_i r_i ∇²r_i`` in the positions, by differences over ``blocks`` (module docstring; per
    block ``C_q = Q Λ Qᵀ``, its rows ``Λ₊^½ Qᵀ``): the model adds them to the Jacobian's rows,
    so one Gram product gives Gauss-Newton and curvature. None where a perturbed Jacobian is
    not positions-only or a difference is not finite."""
    M = blocks.members
    if M.size == 0:
        return None
    flat = np.asarray(trajectory.positions, dtype=float).reshape(-1)
    valid = M >= 0
    if blocks.n_colors <= BY_RESIDUALS:
        C = _by_residuals(term, trajectory, r, blocks, flat, valid)
    else:
        C = _by_jacobian(term, trajectory, r, J, blocks, flat, valid)
        if C is None:
            return None
    F = np.empty_like(C)
    if not K.psd_rows(C, blocks.size, F):
        return None
    return Rows(blocks.indptr, blocks.indices, F[np.broadcast_to(valid[:, None, :], F.shape)], (M.size, J.shape[1]))
