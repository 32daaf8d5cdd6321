"""Band-ordered step QPs: the SCP model Hessian in LAPACK band storage, its Cholesky test, and the
exact step on a predicted active set, verified by the QP's optimality conditions.

The distance MPC couples two followers only through an edge, so with the followers ordered by
reverse Cuthill-McKee (each follower's inputs together) the Hessian is a band matrix: for the
triangle strip of :meth:`~relaxmpc.formation.Graph.minimally_rigid` the half-bandwidth is
``3 * 2 Nc - 1`` whatever N, and a Cholesky factorization costs O(n kd²), linear in the fleet.

The step QP

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi

(D the increment operator) is solved here on a predicted active set W (the previous SCP
iteration's, which rarely changes near a solution): the fixed inputs and the steps tied together
by active rate rows are eliminated (:func:`active_set_step`; the reduced Hessian keeps the band),
and the solution is returned only if it is primal feasible and its multipliers have the right
signs. For a convex QP those conditions are sufficient, so it is the QP's exact solution. A wrong
prediction is corrected by a few primal-dual active-set steps (:meth:`BandStepSolver.predicted_step`);
if that does not end at an optimal set, the caller solves the QP with PIQP.

The band Cholesky, solve and product are compiled loops: at these sizes (kd ~ 24) LAPACK's
``dpbtrf`` runs its unblocked path, one level-2 call per column, and took 2x longer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee

from .distance import njit

PRIMAL_TOL = 1e-10  # feasibility of the inactive constraints at the predicted solution
DUAL_TOL = 1e-10  # multiplier sign tolerance, relative to max(1, |g|_inf)
ACTIVE_TOL = 1e-8  # a constraint this close to its bound at a QP solution is predicted active
CORRECTIONS = 10  # primal-dual active-set corrections of a wrong prediction before PIQP ...
DENSE_CORRECTIONS = 3  # ... and when the band is the whole matrix (each attempt costs O(n³))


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
    for j in range(n):
        i = np.arange(max(0, j - kd), j + 1)
        lookup[perm[i], perm[j]] = (kd + i - j) * n + j
    structure = sp.csc_matrix(sp.kron(np.ones((Nc, Nc)), sp.kron(coupled.astype(float), np.ones((2, 2)))))
    structure.eliminate_zeros()  # kron of block formats stores the zero blocks
    upper = sp.triu(structure, format="csc")
    upper.sort_indices()
    r = upper.indices.astype(np.int64)
    c = np.repeat(np.arange(n), np.diff(upper.indptr))
    gather = np.where(lookup[r, c] >= 0, lookup[r, c], lookup[c, r])
    assert np.all(gather >= 0), "a coupled pair outside the band"
    return BandLayout(n, kd, perm, position, lookup, (r, upper.indptr.astype(np.int64)), gather)


class BandStepSolver:
    """Cholesky test, free step and active-set step for one band layout (original variable
    order at the interface; the compiled kernels below work in band positions)."""

    def __init__(self, layout: BandLayout, width: int):
        self.layout, self.width = layout, width
        self.factor = np.empty(layout.size)
        self.active = None  # int8 (2n): +1 upper, -1 lower, 0 inactive; bounds then rate rows
        self.verified = 0  # steps found on the predicted active set

    def positive_definite(self, H: np.ndarray) -> bool:
        """Cholesky-factorize the band H (kept for :meth:`free_step`); False when it fails."""
        self.factor[:] = H
        return band_cholesky(self.factor, self.layout.kd, self.layout.n)

    def free_step(self, g: np.ndarray) -> np.ndarray:
        """The unconstrained minimizer ``-H⁻¹g`` (after a successful :meth:`positive_definite`)."""
        lay = self.layout
        x = -g[lay.perm]
        band_solve(self.factor, lay.kd, lay.n, x)
        step = np.empty(lay.n)
        step[lay.perm] = x
        return step

    def product(self, H: np.ndarray, x: np.ndarray) -> np.ndarray:
        """H @ x in the original variable order."""
        lay = self.layout
        out = np.empty(lay.n)
        band_product(H, lay.kd, lay.n, x[lay.perm], out)
        result = np.empty(lay.n)
        result[lay.perm] = out
        return result

    def rate_rows(self, step: np.ndarray) -> np.ndarray:
        """``D step``: each input's change from the step before (the first step: the step itself)."""
        Dstep = step.copy()
        Dstep[self.width:] -= step[:-self.width]
        return Dstep

    def remember(self, step, lo, hi, dlo, dhi) -> None:
        """Predict the next QP's active set from this QP's solution."""
        Dstep = self.rate_rows(step)
        scale_b = np.maximum(1.0, np.abs(hi - lo))
        scale_r = np.maximum(1.0, np.abs(dhi - dlo))
        upper = np.concatenate([step >= hi - ACTIVE_TOL * scale_b, Dstep >= dhi - ACTIVE_TOL * scale_r])
        lower = np.concatenate([step <= lo + ACTIVE_TOL * scale_b, Dstep <= dlo + ACTIVE_TOL * scale_r])
        self.active = np.where(upper, 1, np.where(lower, -1, 0)).astype(np.int8)

    def predicted_step(self, H, g, lo, hi, dlo, dhi):
        """The QP's solution from the predicted active set, or None.

        :func:`active_set_step` on the prediction; while its answer is not optimal (and at most
        ``CORRECTIONS`` times, ``DENSE_CORRECTIONS`` when the band is more than half the matrix)
        the active set is corrected in one primal-dual active-set step:
        constraints with wrong-signed multipliers leave, violated ones enter. Each answer is
        kept only if it passes the optimality test, so a wrong prediction costs time, never
        accuracy."""
        if self.active is None:
            return None
        lay, w = self.layout, self.width
        act, previous = self.active, None
        tol = PRIMAL_TOL * max(1.0, float(np.max(np.abs(g))))
        dual = DUAL_TOL * max(1.0, float(np.max(np.abs(g))))
        corrections = DENSE_CORRECTIONS if 2 * (lay.kd + 1) > lay.n else CORRECTIONS
        for _ in range(corrections + 1):
            status, step, mult = active_set_step(H, lay.kd, lay.perm, lay.position, g, lo, hi, dlo, dhi, act,
                                                 w, PRIMAL_TOL, DUAL_TOL)
            if status == 1:
                self.active = act
                self.verified += 1
                return step
            if status < 0:
                return None
            Dstep = self.rate_rows(step)
            new = act.copy()
            new[((act > 0) & (mult < -dual)) | ((act < 0) & (mult > dual))] = 0
            value = np.concatenate([step, Dstep])
            new[(act == 0) & (value > np.concatenate([hi, dhi]) + tol)] = 1
            new[(act == 0) & (value < np.concatenate([lo, dlo]) - tol)] = -1
            if np.array_equal(new, act) or (previous is not None and np.array_equal(new, previous)):
                return None  # no progress, or cycling between two sets
            previous, act = act, new
        return None


# ------------------------------------------------------------------ compiled band linear algebra
# (LAPACK's dpbtrf: 150-180 µs at n = 152, kd = 23; these loops: ~70 µs; tests compare them)
@njit(cache=True)
def band_cholesky(ab, kd, n):
    """In-place upper band Cholesky ``H = UᵀU`` of ``ab`` (flat, ``ab[(kd + i - j) n + j] =
    H[i, j]`` for i <= j); returns False (ab partly overwritten) if H is not positive definite."""
    for j in range(n):
        first = max(0, j - kd)
        for i in range(first, j + 1):
            s = ab[(kd + i - j) * n + j]
            for k in range(max(first, i - kd), i):
                s -= ab[(kd + k - i) * n + i] * ab[(kd + k - j) * n + j]
            if i < j:
                ab[(kd + i - j) * n + j] = s / ab[kd * n + i]
            elif s <= 0.0 or not np.isfinite(s):
                return False
            else:
                ab[kd * n + j] = np.sqrt(s)
    return True


@njit(cache=True)
def band_solve(U, kd, n, b):
    """Solve ``UᵀU x = b`` in place (U from :func:`band_cholesky`)."""
    for i in range(n):  # Uᵀ y = b
        s = b[i]
        for k in range(max(0, i - kd), i):
            s -= U[(kd + k - i) * n + i] * b[k]
        b[i] = s / U[kd * n + i]
    for i in range(n - 1, -1, -1):  # U x = y
        s = b[i]
        for j in range(i + 1, min(n, i + kd + 1)):
            s -= U[(kd + i - j) * n + j] * b[j]
        b[i] = s / U[kd * n + i]


@njit(cache=True)
def band_product(ab, kd, n, x, out):
    """``out = H x`` for the symmetric band H stored (upper) in ab."""
    for i in range(n):
        out[i] = ab[kd * n + i] * x[i]
    for j in range(n):
        for i in range(max(0, j - kd), j):
            h = ab[(kd + i - j) * n + j]
            out[i] += h * x[j]
            out[j] += h * x[i]


@njit(cache=True)
def active_set_step(ab, kd, perm, position, g, lo, hi, dlo, dhi, act, width, primal_tol, dual_tol):
    """The step QP's solution on the active set ``act`` (2n: +1 upper, -1 lower, 0 inactive; the
    first n for the bounds on δ, the last n for the rate rows Dδ).

    Returns ``(status, step, multipliers)``: status 1 when the step is optimal, 0 when some
    inactive constraint is violated or some multiplier (``multipliers``, 2n, of the active
    constraints) has the wrong sign, -1 when the active set is degenerate.

    Each input coordinate's steps form a chain linked by the rate rows ``δ_i - δ_{i-w}``: the
    active rows split it into groups that move together (``δ = y + offset``); a group holding a
    fixed input (an active bound, or an active first-step rate row, which bounds δ_i alone) is
    fixed whole. The group representatives stay in their follower's block of the band ordering,
    so the reduced Hessian ``TᵀHT`` keeps the band. After one band solve, the multipliers follow
    along each chain from the stationarity rows; the answer is returned only if the inactive
    constraints hold and every multiplier has its sign (sufficient for a convex QP).
    """
    n = g.size
    w = width
    steps = n // w
    own = np.zeros(n, np.int64)  # 0: none, 1: bound, 2: first-step rate row
    value = np.zeros(n)
    rep = np.full(n, -1, np.int64)  # representative (original index) of a free group member
    step = np.zeros(n)
    mult = np.zeros(2 * n)
    for i in range(n):
        if act[i] != 0:
            own[i] = 1
            value[i] = hi[i] if act[i] > 0 else lo[i]
        if i < w and act[n + i] != 0:  # the first-step rate row bounds δ_i alone
            bound = dhi[i] if act[n + i] > 0 else dlo[i]
            if own[i] != 0:  # both bounds of δ_i active: keep the binding one, else degenerate
                if act[i] != act[n + i]:
                    return -1, step, mult
                if (act[i] > 0 and bound >= value[i]) or (act[i] < 0 and bound <= value[i]):
                    continue
            own[i] = 2
            value[i] = bound
    # link[i]: rate row i (i >= w) ties δ_i to δ_{i-w}; a row that would tie two fixed inputs
    # together is left out (its feasibility is checked at the end, its multiplier is 0)
    link = np.zeros(n, np.bool_)
    for i in range(w, n):
        link[i] = act[n + i] != 0
    for b in range(w):
        s = 0
        while s < steps:
            end = s
            fixed_at = s if own[b + s * w] != 0 else -1
            while end + 1 < steps and link[b + (end + 1) * w]:
                if own[b + (end + 1) * w] != 0:
                    if fixed_at >= 0:
                        link[b + (end + 1) * w] = False
                        break
                    fixed_at = end + 1
                end += 1
            if fixed_at >= 0:
                for t in range(fixed_at + 1, end + 1):
                    i = b + t * w
                    value[i] = value[i - w] + (dhi[i] if act[n + i] > 0 else dlo[i])
                for t in range(fixed_at - 1, s - 1, -1):
                    i = b + t * w
                    value[i] = value[i + w] - (dhi[i + w] if act[n + i + w] > 0 else dlo[i + w])
            else:
                r0 = b + s * w
                value[r0] = 0.0  # offsets within the group
                rep[r0] = r0
                for t in range(s + 1, end + 1):
                    i = b + t * w
                    value[i] = value[i - w] + (dhi[i] if act[n + i] > 0 else dlo[i])
                    rep[i] = r0
            s = end + 1
    # reduced band system in band positions: representatives carry TᵀHT and -Tᵀ(g + H t0)
    t0 = np.empty(n)
    for k in range(n):
        t0[k] = value[perm[k]]
    Ht0 = np.empty(n)
    band_product(ab, kd, n, t0, Ht0)
    reduced = np.zeros(ab.size)
    rhs = np.zeros(n)
    for k in range(n):
        i = perm[k]
        if rep[i] >= 0:
            rhs[position[rep[i]]] -= g[i] + Ht0[k]
        if rep[i] != i:
            reduced[kd * n + k] = 1.0  # identity row (fixed input or non-representative): y = 0
    for j in range(n):
        rj = rep[perm[j]]
        if rj < 0:
            continue
        Q = position[rj]
        for i in range(max(0, j - kd), j + 1):
            ri = rep[perm[i]]
            if ri < 0:
                continue
            P = position[ri]
            h = ab[(kd + i - j) * n + j]
            if h == 0.0:
                continue
            lo_, hi_ = (P, Q) if P <= Q else (Q, P)
            if hi_ - lo_ > kd:  # (cannot happen for coupled followers) the band would not hold it
                return -1, step, mult
            if P == Q and i != j:
                h *= 2.0
            reduced[(kd + lo_ - hi_) * n + hi_] += h
    if not band_cholesky(reduced, kd, n):
        return -1, step, mult
    band_solve(reduced, kd, n, rhs)
    for i in range(n):
        if rep[i] >= 0:
            step[i] = rhs[position[rep[i]]] + value[i]
        else:
            step[i] = value[i]
    # stationarity G + Dᵀλ + ν = 0 along each chain (G = Hδ + g); signs and primal feasibility
    x = np.empty(n)
    for k in range(n):
        x[k] = step[perm[k]]
    Hx = np.empty(n)
    band_product(ab, kd, n, x, Hx)
    G = np.empty(n)
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    for k in range(n):
        G[perm[k]] = Hx[k] + g[perm[k]]
    optimal = True
    for b in range(w):
        s = 0
        while s < steps:
            end = s
            while end + 1 < steps and link[b + (end + 1) * w]:
                end += 1
            fixed_at = -1
            for t in range(s, end + 1):
                if own[b + t * w] != 0:
                    fixed_at = t
            # lam[t]: multiplier of the rate row at step t of this chain (t in s+1..end)
            lam_next = 0.0  # the row after the group is inactive
            stop = fixed_at if fixed_at >= 0 else s
            for t in range(end, stop, -1):  # backward: G_t + lam_t - lam_{t+1} = 0
                i = b + t * w
                lam = lam_next - G[i]
                mult[n + i] = lam
                lam_next = lam
            if fixed_at < 0:
                if abs(G[b + s * w] - lam_next) > 1e-8 * scale:  # the representative's stationarity
                    return -1, step, mult
            else:
                lam_prev = 0.0  # forward from the group's start: lam_{t+1} = G_t + lam_t
                for t in range(s, fixed_at):
                    i = b + t * w
                    lam = G[i] + lam_prev
                    mult[n + i + w] = lam
                    lam_prev = lam
                i = b + fixed_at * w
                mult[i if own[i] == 1 else n + i] = -(G[i] + lam_prev - lam_next)
            s = end + 1
    tol = primal_tol * scale
    for k in range(2 * n):
        if (act[k] > 0 and mult[k] < -dual_tol * scale) or (act[k] < 0 and mult[k] > dual_tol * scale):
            optimal = False
    for i in range(n):
        if step[i] > hi[i] + tol or step[i] < lo[i] - tol:
            optimal = False
        d = step[i] - (step[i - w] if i >= w else 0.0)
        if d > dhi[i] + tol or d < dlo[i] - tol:
            optimal = False
    return (1 if optimal else 0), step, mult


def warm_up() -> None:
    """Compile (first run) or load (cached) the band kernels on a tiny problem, so that the first
    solve of a process is not charged for them."""
    n, kd = 2, 1
    ab = np.array([0.0, 0.5, 2.0, 2.0])  # H = [[2, 0.5], [0.5, 2]] in upper band storage
    x, out = np.ones(n), np.empty(n)
    band_product(ab, kd, n, x, out)
    factor = ab.copy()
    band_cholesky(factor, kd, n)
    band_solve(factor, kd, n, x)
    order = np.arange(n, dtype=np.int64)
    bounds = np.ones(n)
    active_set_step(ab, kd, order, order, x, -bounds, bounds, -bounds, bounds, np.zeros(2 * n, np.int8), 1,
                    PRIMAL_TOL, DUAL_TOL)
