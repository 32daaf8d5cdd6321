"""The block layout of the decision vector: one block of ``b = nu Nc`` variables per follower,
dense ``b x b`` blocks of the SCP model Hessian for each follower and each pair of followers that
some cost term couples, the followers in a fill-reducing elimination order.

z is time-major, ``z[j * width + f * nu + c]`` the input component c of follower f at control step
j (``width = F nu``); within its block, follower f's variable (j, c) is local index ``l = j nu + c``.
A cost term couples two followers when its value depends on both of their inputs (an edge of the
formation graph for the distance and bearing terms, every pair for the centroid term); only
those pairs have blocks, so the model Hessian of the paper's problem on a minimally rigid graph has
O(N) blocks whatever the fleet size.

The followers are eliminated in the approximate-minimum-degree order of the coupling graph (QDLDL's
AMD, once per shape) and the symbolic factorization adds the fill blocks. Storage:
``diag[k]`` is the full diagonal block of the follower eliminated k-th; ``off[s]`` the block
(i, k), i > k in elimination positions, for ``s`` in ``colptr[k]:colptr[k + 1]`` with
``rows[s] = i``; ``slot[i, k]`` finds it; ``structural[s]`` marks the blocks that can hold model
entries (the rest are fill, zero in H).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True, eq=False)
class BlockLayout:
    """The symbolic structure of one problem shape (see the module docstring)."""

    n_followers: int
    nu: int
    control_horizon: int
    order: np.ndarray  # order[k]: the follower eliminated k-th
    position: np.ndarray  # position[f]: its elimination position
    colptr: np.ndarray
    rows: np.ndarray
    slot: np.ndarray  # (F, F) int64, -1 where no block
    structural: np.ndarray
    zindex: np.ndarray  # (F, b): z index of local variable l of block k
    block_of: np.ndarray  # (n,): elimination position of z index i
    local_of: np.ndarray  # (n,): its local index
    pairs: tuple  # the coupled follower pairs (f, g), f < g

    @property
    def block(self) -> int:
        """b = nu Nc, the variables per follower."""
        return self.nu * self.control_horizon

    @property
    def width(self) -> int:
        """F nu: the stride of z from one control step to the next."""
        return self.n_followers * self.nu

    @property
    def n(self) -> int:
        """The number of variables."""
        return self.n_followers * self.block

    @property
    def n_off(self) -> int:
        """The number of off-diagonal blocks (structural and fill)."""
        return int(self.rows.size)

    @property
    def full(self) -> np.ndarray:
        """Every block's size (the unreduced system)."""
        return np.full(self.n_followers, self.block, dtype=np.int64)

    def pair_slot(self, f: int, g: int) -> int:
        """The off block of followers f and g (-1 when they are not coupled)."""
        a, c = self.position[f], self.position[g]
        return int(self.slot[max(a, c), min(a, c)])

    def to_blocks(self, x: np.ndarray) -> np.ndarray:
        """A z-ordered vector as (F, b) blocks in elimination order."""
        return x[self.zindex]

    def to_z(self, xb: np.ndarray) -> np.ndarray:
        """(F, b) blocks back to a z-ordered vector."""
        out = np.empty(self.n)
        out[self.zindex] = xb
        return out

    def sparse_upper(self) -> tuple:
        """The structural upper triangle of H as CSC in z order, for sparse QP solvers:
        ``((indices, indptr), gather)`` with ``gather`` an index into
        ``concatenate([diag.ravel(), off.ravel()])``."""
        return _sparse_upper(self)


def amd_order(n: int, pairs) -> np.ndarray:
    """Approximate minimum degree order of a graph on n vertices (QDLDL's AMD on its Laplacian
    plus a dominant diagonal)."""
    if n <= 2 or not len(pairs):
        return np.arange(n)
    import qdldl
    import scipy.sparse as sp

    a = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    rows = np.concatenate([a[:, 0], a[:, 1], np.arange(n)])
    cols = np.concatenate([a[:, 1], a[:, 0], np.arange(n)])
    vals = np.concatenate([-np.ones(2 * len(a)), np.full(n, 2.0 * n)])
    A = sp.csc_matrix((vals, (rows, cols)), shape=(n, n))
    _, _, perm = qdldl.Solver(A).factors()
    return np.asarray(perm, dtype=np.int64)


@lru_cache(maxsize=64)
def block_layout(n_followers: int, nu: int, control_horizon: int, pairs: tuple) -> BlockLayout:
    """The layout for F followers with ``nu`` inputs each over Nc steps and the follower pairs
    ``pairs`` (0-based, any order) coupled."""
    F, Nc = n_followers, control_horizon
    b, width = nu * Nc, F * nu
    pairs = tuple(sorted({(min(f, g), max(f, g)) for f, g in pairs if f != g}))
    order = amd_order(F, pairs)
    position = np.empty(F, dtype=np.int64)
    position[order] = np.arange(F)
    below: list[set] = [set() for _ in range(F)]
    structural_pairs = set()
    for f, g in pairs:
        k, i = sorted((int(position[f]), int(position[g])))
        below[k].add(i)
        structural_pairs.add((i, k))
    for k in range(F):  # symbolic elimination: the later neighbours of k become a clique
        later = sorted(below[k])
        if later:
            below[later[0]].update(later[1:])
    colptr = np.zeros(F + 1, dtype=np.int64)
    rows_list: list[int] = []
    for k in range(F):
        rows_list += sorted(below[k])
        colptr[k + 1] = len(rows_list)
    rows = np.array(rows_list, dtype=np.int64)
    slot = np.full((F, F), -1, dtype=np.int64)
    structural = np.zeros(rows.size, dtype=np.bool_)
    for k in range(F):
        for s in range(colptr[k], colptr[k + 1]):
            slot[rows[s], k] = s
            structural[s] = (int(rows[s]), k) in structural_pairs
    j, c = np.divmod(np.arange(b), nu)
    zindex = (j[None, :] * width + order[:, None] * nu + c[None, :]).astype(np.int64)
    block_of = np.empty(F * b, dtype=np.int64)
    local_of = np.empty(F * b, dtype=np.int64)
    block_of[zindex] = np.arange(F)[:, None]
    local_of[zindex] = np.arange(b)[None, :]
    for arr in (order, position, colptr, rows, slot, structural, zindex, block_of, local_of):
        arr.flags.writeable = False
    return BlockLayout(F, nu, Nc, order, position, colptr, rows, slot, structural, zindex, block_of, local_of,
                       pairs)


def _sparse_upper(lay: BlockLayout):
    F, b = lay.n_followers, lay.block
    zi = lay.zindex
    li, lj = np.meshgrid(np.arange(b), np.arange(b), indexing="ij")
    entries_r, entries_c, source = [], [], []
    for k in range(F):
        rr, cc = zi[k][li], zi[k][lj]
        keep = rr <= cc
        entries_r.append(rr[keep])
        entries_c.append(cc[keep])
        source.append((k * b * b + li * b + lj)[keep])
    base_off = F * b * b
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
    r = np.concatenate(entries_r) if entries_r else np.zeros(0, np.int64)
    c = np.concatenate(entries_c) if entries_c else np.zeros(0, np.int64)
    src = np.concatenate(source) if source else np.zeros(0, np.int64)
    order = np.lexsort((r, c))
    r, c, src = r[order], c[order], src[order]
    indptr = np.zeros(lay.n + 1, dtype=np.int64)
    np.add.at(indptr, c + 1, 1)
    return (r.astype(np.int64), np.cumsum(indptr)), src
