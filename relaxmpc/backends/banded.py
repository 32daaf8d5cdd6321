"""Band-ordered step QPs: the SCP model Hessian in LAPACK band storage, its Cholesky test, and the
exact step on a predicted active set, verified by the QP's optimality conditions.

The distance MPC couples two followers only through an edge, so with the followers ordered by
reverse Cuthill-McKee (each follower's inputs together) the Hessian is a band matrix: for the
triangle strip of :meth:`~relaxmpc.formation.Graph.minimally_rigid` the half-bandwidth is
``3 * 2 Nc - 1`` whatever N, and a Cholesky factorization costs O(n kd²), linear in the fleet.

The step QP

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi

(D the increment operator) is solved here on a predicted active set W (the previous SCP
iteration's, which rarely changes near a solution): the fixed inputs are eliminated (their rows
and columns of H replaced by the identity, which keeps the band), the active rate rows enter
through a Schur complement, and the solution is returned only if it is primal feasible and its
multipliers have the right signs. For a convex QP those conditions are sufficient, so it is the
QP's exact solution; otherwise the caller solves the QP with PIQP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import blas, lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee

PRIMAL_TOL = 1e-10  # feasibility of the inactive constraints at the predicted solution
DUAL_TOL = 1e-10  # multiplier sign tolerance, relative to max(1, |g|_inf)
ACTIVE_TOL = 1e-8  # a constraint this close to its bound at a QP solution is predicted active


@dataclass(frozen=True)
class BandLayout:
    """Where each Hessian entry lives in band storage.

    ``perm[k]`` is the original index at band position k (``position`` its inverse). The band
    array is LAPACK's upper storage ``ab[kd + i - j, j] = H[i, j]`` (i <= j band positions),
    flattened row-major; ``lookup[a, b]`` is the slot of H[a, b] (original indices; -1 for the
    lower triangle and outside the band), as :func:`relaxmpc.backends.kernels.model` expects.
    """

    n: int
    kd: int
    perm: np.ndarray
    position: np.ndarray
    lookup: np.ndarray
    slot_row: np.ndarray  # band position of each slot's row and column (-1: unused corner)
    slot_col: np.ndarray
    pattern: tuple  # (indices, indptr): the structural upper triangle (CSC, original order)
    gather: np.ndarray  # slot of each entry of ``pattern`` (the sparse QP's P data)

    @property
    def diagonal(self) -> np.ndarray:
        return np.diagonal(self.lookup)

    @property
    def size(self) -> int:
        return (self.kd + 1) * self.n


def band_layout(coupled: np.ndarray, control_horizon: int) -> BandLayout:
    """The band layout of the SCP Hessian for followers coupled as ``coupled`` (F x F, boolean,
    diagonal set) with ``control_horizon`` input steps; variables are time-major,
    ``index = step * 2F + 2 f + c``."""
    F, Nc = coupled.shape[0], control_horizon
    width, n = 2 * F, 2 * F * control_horizon
    order = reverse_cuthill_mckee(sp.csr_matrix(coupled.astype(float)), symmetric_mode=True)
    perm = np.array([step * width + 2 * f + c for f in order for step in range(Nc) for c in range(2)],
                    dtype=np.int64)
    position = np.empty(n, dtype=np.int64)
    position[perm] = np.arange(n)
    rank = np.empty(F, dtype=np.int64)
    rank[order] = np.arange(F)
    fa, fb = np.nonzero(coupled)
    kd = int(2 * Nc * (np.max(np.abs(rank[fa] - rank[fb])) + 1) - 1)
    lookup = np.full((n, n), -1, dtype=np.int64)
    slot_row = np.full((kd + 1) * n, -1, dtype=np.int64)
    slot_col = np.full((kd + 1) * n, -1, dtype=np.int64)
    for j in range(n):
        i = np.arange(max(0, j - kd), j + 1)
        slots = (kd + i - j) * n + j
        lookup[perm[i], perm[j]] = slots
        slot_row[slots], slot_col[slots] = i, j
    structure = sp.csc_matrix(sp.kron(np.ones((Nc, Nc)), sp.kron(coupled.astype(float), np.ones((2, 2)))))
    upper = sp.triu(structure, format="csc")
    upper.sort_indices()
    r = upper.indices.astype(np.int64)
    c = np.repeat(np.arange(n), np.diff(upper.indptr))
    gather = np.where(lookup[r, c] >= 0, lookup[r, c], lookup[c, r])
    return BandLayout(n, kd, perm, position, lookup, slot_row, slot_col,
                      (r, upper.indptr.astype(np.int64)), gather)


class BandStepSolver:
    """Cholesky test, free step and predicted-active-set step for one band layout (all in the
    original variable order at the interface)."""

    def __init__(self, layout: BandLayout, width: int):
        self.layout, self.width = layout, width
        n, kd = layout.n, layout.kd
        self.factor = None
        self.active = None  # (upper, lower) boolean masks over the 2n constraints
        # band positions of each rate row's two variables (the first step has one: -1)
        i = np.arange(n)
        self._rate_a = layout.position[i]
        self._rate_b = layout.position[np.maximum(i - width, 0)]  # used for i >= width only
        self._diag_slots = kd * n + np.arange(n)
        self.verified = 0  # steps found on the predicted active set

    def band(self, H: np.ndarray) -> np.ndarray:
        return H.reshape(self.layout.kd + 1, self.layout.n)

    def positive_definite(self, H: np.ndarray) -> bool:
        """Cholesky-factorize the band H (kept for :meth:`free_step`); False when it fails."""
        c, info = lapack.dpbtrf(self.band(H), lower=0)
        self.factor = c if info == 0 else None
        return info == 0

    def free_step(self, g: np.ndarray) -> np.ndarray:
        """The unconstrained minimizer ``-H⁻¹g`` (after a successful :meth:`positive_definite`)."""
        lay = self.layout
        x, _ = lapack.dpbtrs(self.factor, -g[lay.perm], lower=0)
        step = np.empty(lay.n)
        step[lay.perm] = x
        return step

    def _product(self, H: np.ndarray, x_band: np.ndarray) -> np.ndarray:
        return blas.dsbmv(self.layout.kd, 1.0, self.band(H), x_band, lower=0)

    def product(self, H: np.ndarray, x: np.ndarray) -> np.ndarray:
        """H @ x in the original variable order."""
        out = np.empty(self.layout.n)
        out[self.layout.perm] = self._product(H, x[self.layout.perm])
        return out

    def remember(self, step, lo, hi, dlo, dhi) -> None:
        """Predict the next QP's active set from this QP's solution."""
        n = self.layout.n
        Dstep = step.copy()
        Dstep[self.width:] -= step[:-self.width]
        scale_b = np.maximum(1.0, np.abs(hi - lo))
        scale_r = np.maximum(1.0, np.abs(dhi - dlo))
        upper = np.concatenate([step >= hi - ACTIVE_TOL * scale_b, Dstep >= dhi - ACTIVE_TOL * scale_r])
        lower = np.concatenate([step <= lo + ACTIVE_TOL * scale_b, Dstep <= dlo + ACTIVE_TOL * scale_r])
        lower &= ~upper
        self.active = (upper, lower) if len(upper) == 2 * n else None

    def predicted_step(self, H, g, lo, hi, dlo, dhi):
        """The QP's solution on the predicted active set, or None when the prediction does not
        satisfy the optimality conditions (or there is none).

        Fixed inputs are the active bounds and the active first-step rate rows (``D``'s first
        2F rows act on one input each); the other active rate rows enter through the Schur
        complement ``S = A H_r⁻¹ Aᵀ`` (one band triangular solve with the reduced factor).
        """
        if self.active is None:
            return None
        lay, n, w = self.layout, self.layout.n, self.width
        up, low = self.active
        box_up, box_low = up[:n], low[:n]
        first_up, first_low = np.zeros(n, bool), np.zeros(n, bool)
        first_up[:w], first_low[:w] = up[n:n + w], low[n:n + w]
        box = box_up | box_low
        first = first_up | first_low
        if np.any(box & first):  # two active constraints on one input: degenerate
            return None
        fixed = box | first
        rate_up, rate_low = up[n:], low[n:]
        rates = np.flatnonzero(rate_up[w:] | rate_low[w:]) + w
        if np.any(fixed[rates] & fixed[rates - w]):  # a rate row on fixed inputs only: degenerate
            return None
        perm = lay.perm
        value = np.select([box_up, box_low, first_up, first_low], [hi, lo, dhi, dlo], 0.0)
        fixed_b, value_b = fixed[perm], value[perm]
        # reduced system: H with the fixed rows/columns replaced by the identity (band kept)
        reduced = self.band(H).copy()
        flat = reduced.reshape(-1)
        used = lay.slot_row >= 0
        touched = used & (fixed_b[np.maximum(lay.slot_row, 0)] | fixed_b[np.maximum(lay.slot_col, 0)])
        flat[touched] = 0.0
        flat[self._diag_slots[fixed_b]] = 1.0
        rhs = -g[perm] - self._product(H, value_b)
        rhs[fixed_b] = value_b[fixed_b]
        factor, info = lapack.dpbtrf(reduced, lower=0)
        if info != 0:
            return None
        step_b, _ = lapack.dpbtrs(factor, rhs, lower=0)
        Dt_lam = np.zeros(n)
        if len(rates):
            # the active rows of D (band positions) on the free inputs, and their right-hand sides
            a, b = self._rate_a[rates], self._rate_b[rates]
            k = np.arange(len(rates))
            A = np.zeros((len(rates), n))
            A[k, a] = np.where(fixed_b[a], 0.0, 1.0)
            A[k, b] = np.where(fixed_b[b], 0.0, -1.0)
            target = np.where(rate_up[rates], dhi[rates], dlo[rates])
            target -= np.where(fixed_b[a], value_b[a], 0.0) - np.where(fixed_b[b], value_b[b], 0.0)
            W, info = lapack.dtbtrs(factor, A.T, uplo="U", trans="T", diag="N")  # U⁻ᵀAᵀ
            if info != 0:
                return None
            try:
                multipliers = np.linalg.solve(W.T @ W, A @ step_b - target)
            except np.linalg.LinAlgError:
                return None
            correction, _ = lapack.dtbtrs(factor, W @ multipliers, uplo="U", trans="N", diag="N")
            step_b = step_b - correction
            scale = max(1.0, float(np.max(np.abs(g))))
            if np.any(multipliers[rate_up[rates]] < -DUAL_TOL * scale) or \
                    np.any(multipliers[rate_low[rates]] > DUAL_TOL * scale):
                return None
            lam = np.zeros(n)
            lam[rates] = multipliers
            Dt_lam = lam.copy()
            Dt_lam[:-w] -= lam[w:]
        step = np.empty(n)
        step[perm] = step_b
        # optimality: Hδ + g + Dᵀλ + ν = 0 with ν the fixed inputs' multipliers, >= 0 on upper
        # bounds and <= 0 on lower ones
        scale = max(1.0, float(np.max(np.abs(g))))
        gradient = np.empty(n)
        gradient[perm] = self._product(H, step_b)
        gradient += g + Dt_lam
        nu = -gradient
        if np.any(nu[box_up | first_up] < -DUAL_TOL * scale) or np.any(nu[box_low | first_low] > DUAL_TOL * scale):
            return None
        if np.max(np.abs(gradient[~fixed]), initial=0.0) > 1e-8 * scale:  # lost accuracy
            return None
        Dstep = step.copy()
        Dstep[w:] -= step[:-w]
        tol = PRIMAL_TOL * scale
        if np.any(step > hi + tol) or np.any(step < lo - tol) or np.any(Dstep > dhi + tol) or \
                np.any(Dstep < dlo - tol):
            return None
        self.verified += 1
        return step
