"""The SCP step QP solved exactly on a predicted active set, in block storage
(:mod:`relaxmpc.kernels.blocks`), verified by the QP's optimality conditions.

The step QP of the distance MPC with box input limits is

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi

(D the increment operator: each input's change from the step before). On a working set W (which
bounds and rate rows hold with equality) the inputs fixed by bounds or by first-step rate rows
are eliminated, and so are the steps tied together by active rate rows: each input coordinate's
steps form a chain, and a group of steps joined by active rows moves as one variable, held by
its first member (:func:`chain_groups`). Every group lies inside one follower's block, so the
reduced Hessian ``TᵀHT`` has H's block pattern and one block Cholesky gives the step. The
multipliers then follow along each chain from the stationarity rows; the step is returned as
optimal only if the inactive constraints hold and every multiplier has its sign, which for a
convex QP is sufficient: it is then the QP's exact solution.

:class:`ActiveSetQP` drives it: the working set predicted from the previous QP's solution (the
first time: the constraints tight at z), corrected while the answer is not optimal by
primal-dual active-set steps (wrong-signed multipliers leave, violated constraints enter), and
given up on (None: the caller solves the QP another way) when a correction repeats a set or
changes more constraints than the one before (measured on the transient family: the corrections
that end optimal change fewer constraints each time; the ones that do not, more).
"""

from __future__ import annotations

import numpy as np

from . import blocks
from .distance import njit

PRIMAL_TOL = 1e-10  # feasibility of the inactive constraints, relative to max(1, |g|_inf)
DUAL_TOL = 1e-10  # multiplier sign tolerance, relative to max(1, |g|_inf)
ACTIVE_TOL = 1e-8  # a constraint this close to its bound at a QP solution is predicted active
CORRECTIONS = 10  # primal-dual corrections of a wrong prediction before giving up ...
DIVERGED = 0.25  # ... or as soon as one changes more constraints than the one before, or than this share of n
SMALL = 64  # (up to this many variables a face solve costs microseconds: only cycling stops the corrections)


@njit(cache=True)
def chain_groups(act, lo, hi, dlo, dhi, width):
    """The working set's elimination: ``(status, own, value, rep, link)``.

    ``own[i]``: 0 free, 1 fixed by its bound, 2 fixed by its first-step rate row; ``value[i]``
    its fixed value, or its offset from the group's representative; ``rep[i]`` the
    representative (z index) of a free group member, -1 for fixed inputs; ``link[i]`` whether the
    rate row i (i >= width) ties δ_i to δ_{i-width}. A row that would tie two fixed inputs is left
    out (its feasibility is checked at the end and its multiplier is 0). status -1: the working
    set is degenerate (both bounds of one input active on opposite sides)."""
    n = lo.size
    w = width
    steps = n // w
    own = np.zeros(n, np.int64)
    value = np.zeros(n)
    rep = np.full(n, -1, np.int64)
    link = np.zeros(n, np.bool_)
    for i in range(n):
        if act[i] != 0:
            own[i] = 1
            value[i] = hi[i] if act[i] > 0 else lo[i]
        if i < w and act[n + i] != 0:  # the first-step rate row bounds δ_i alone
            bound = dhi[i] if act[n + i] > 0 else dlo[i]
            if own[i] != 0:  # both bounds of δ_i active: keep the binding one, else degenerate
                if act[i] != act[n + i]:
                    return -1, own, value, rep, link
                if (act[i] > 0 and bound >= value[i]) or (act[i] < 0 and bound <= value[i]):
                    continue
            own[i] = 2
            value[i] = bound
    for i in range(w, n):
        link[i] = act[n + i] != 0
    for c in range(w):
        s = 0
        while s < steps:
            end = s
            fixed_at = s if own[c + s * w] != 0 else -1
            while end + 1 < steps and link[c + (end + 1) * w]:
                if own[c + (end + 1) * w] != 0:
                    if fixed_at >= 0:
                        link[c + (end + 1) * w] = False
                        break
                    fixed_at = end + 1
                end += 1
            if fixed_at >= 0:
                for t in range(fixed_at + 1, end + 1):
                    i = c + t * w
                    value[i] = value[i - w] + (dhi[i] if act[n + i] > 0 else dlo[i])
                for t in range(fixed_at - 1, s - 1, -1):
                    i = c + t * w
                    value[i] = value[i + w] - (dhi[i + w] if act[n + i + w] > 0 else dlo[i + w])
            else:
                r0 = c + s * w
                value[r0] = 0.0
                rep[r0] = r0
                for t in range(s + 1, end + 1):
                    i = c + t * w
                    value[i] = value[i - w] + (dhi[i] if act[n + i] > 0 else dlo[i])
                    rep[i] = r0
            s = end + 1
    return 0, own, value, rep, link


@njit(cache=True)
def chain_multipliers(G, act, own, link, width, scale):
    """Multipliers (2n: bounds, then rate rows) of the working set from the stationarity rows
    ``G + Dᵀλ + ν = 0`` (G = Hδ + g) along each chain; ``ok`` False when a free group's own
    stationarity fails (a degenerate working set)."""
    n = G.size
    w = width
    steps = n // w
    mult = np.zeros(2 * n)
    for c in range(w):
        s = 0
        while s < steps:
            end = s
            while end + 1 < steps and link[c + (end + 1) * w]:
                end += 1
            fixed_at = -1
            for t in range(s, end + 1):
                if own[c + t * w] != 0:
                    fixed_at = t
            lam_next = 0.0  # the row after the group is inactive
            stop = fixed_at if fixed_at >= 0 else s
            for t in range(end, stop, -1):  # backward: G_t + lam_t - lam_{t+1} = 0
                i = c + t * w
                lam = lam_next - G[i]
                mult[n + i] = lam
                lam_next = lam
            if fixed_at < 0:
                if abs(G[c + s * w] - lam_next) > 1e-8 * scale:  # the representative's stationarity
                    return False, mult
            else:
                lam_prev = 0.0  # forward from the group's start: lam_{t+1} = G_t + lam_t
                for t in range(s, fixed_at):
                    i = c + t * w
                    lam = G[i] + lam_prev
                    mult[n + i + w] = lam
                    lam_prev = lam
                i = c + fixed_at * w
                mult[i if own[i] == 1 else n + i] = -(G[i] + lam_prev - lam_next)
            s = end + 1
    return True, mult


@njit(cache=True)
def face_step(diag, off, colptr, rows, slot, structural, zindex, position, g, lo, hi, dlo, dhi, act, width,
              rdiag, roff, primal_tol, dual_tol):
    """The step QP's solution on the working set ``act`` (2n: +1 upper, -1 lower, 0 inactive;
    bounds on δ, then rate rows Dδ), H in block storage (diag, off). ``rdiag``, ``roff`` are
    work arrays of the same shapes.

    Returns ``(status, step, multipliers)``: 1 optimal, 0 some inactive constraint violated or
    some multiplier of the wrong sign, -1 degenerate working set."""
    n = g.size
    F = diag.shape[0]
    b = diag.shape[1]
    w = width
    step = np.zeros(n)
    status, own, value, rep, link = chain_groups(act, lo, hi, dlo, dhi, w)
    if status < 0:
        return -1, step, np.zeros(2 * n)
    # reduced index (in its block) of each variable's representative, -1: fixed; the reduced
    # system keeps only the representatives, so each block shrinks to ``size[k]``
    rloc = np.full((F, b), -1, np.int64)
    size = np.zeros(F, np.int64)
    for k in range(F):
        for l in range(b):
            zi = zindex[k, l]
            if rep[zi] == zi:
                rloc[k, l] = size[k]
                size[k] += 1
        for l in range(b):
            ri = rep[zindex[k, l]]
            if ri >= 0 and ri != zindex[k, l]:
                rloc[k, l] = rloc[k, 2 * (ri // w) + (ri % 2)]
    t0 = np.empty((F, b))
    for k in range(F):
        for l in range(b):
            t0[k, l] = value[zindex[k, l]]
    Ht0 = np.empty((F, b))
    blocks.product(diag, off, colptr, rows, structural, t0, Ht0)
    rhs = np.zeros((F, b))
    for k in range(F):
        D = diag[k]
        R = rdiag[k]
        m = size[k]
        for ra in range(m):
            for rb in range(m):
                R[ra, rb] = 0.0
        for la in range(b):
            ra = rloc[k, la]
            if ra < 0:
                continue
            rhs[k, ra] -= g[zindex[k, la]] + Ht0[k, la]
            for lb in range(b):
                rb = rloc[k, lb]
                if rb >= 0:
                    R[ra, rb] += D[la, lb]
    for k in range(F):
        for s in range(colptr[k], colptr[k + 1]):
            i = rows[s]
            R = roff[s]
            for ra in range(size[i]):
                for rb in range(size[k]):
                    R[ra, rb] = 0.0
            if not structural[s]:
                continue
            B = off[s]
            for la in range(b):
                ra = rloc[i, la]
                if ra < 0:
                    continue
                for lb in range(b):
                    rb = rloc[k, lb]
                    if rb >= 0:
                        R[ra, rb] += B[la, lb]
    if not blocks.cholesky(rdiag, roff, colptr, rows, slot, size):
        return -1, step, np.zeros(2 * n)
    blocks.solve(rdiag, roff, colptr, rows, size, rhs)
    xb = np.empty((F, b))
    for k in range(F):
        for l in range(b):
            zi = zindex[k, l]
            ra = rloc[k, l]
            v = value[zi] + (rhs[k, ra] if ra >= 0 else 0.0)
            step[zi] = v
            xb[k, l] = v
    Hx = np.empty((F, b))
    blocks.product(diag, off, colptr, rows, structural, xb, Hx)
    G = np.empty(n)
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    for k in range(F):
        for l in range(b):
            zi = zindex[k, l]
            G[zi] = Hx[k, l] + g[zi]
    ok, mult = chain_multipliers(G, act, own, link, w, scale)
    if not ok:
        return -1, step, mult
    optimal = True
    for k in range(2 * n):
        if (act[k] > 0 and mult[k] < -dual_tol * scale) or (act[k] < 0 and mult[k] > dual_tol * scale):
            optimal = False
    tol = primal_tol * scale
    for i in range(n):
        if step[i] > hi[i] + tol or step[i] < lo[i] - tol:
            optimal = False
        d = step[i] - (step[i - w] if i >= w else 0.0)
        if d > dhi[i] + tol or d < dlo[i] - tol:
            optimal = False
    return (1 if optimal else 0), step, mult


@njit(cache=True)
def predict_active(step, lo, hi, dlo, dhi, width):
    """The working set a QP solution points to (2n int8: +1 upper, -1 lower; bounds, then rate
    rows): the constraints within ``ACTIVE_TOL`` (relative) of their bounds."""
    n = step.size
    act = np.zeros(2 * n, np.int8)
    for i in range(n):
        d = step[i] - (step[i - width] if i >= width else 0.0)
        sb = max(1.0, abs(hi[i] - lo[i]))
        sr = max(1.0, abs(dhi[i] - dlo[i]))
        if step[i] >= hi[i] - ACTIVE_TOL * sb:
            act[i] = 1
        elif step[i] <= lo[i] + ACTIVE_TOL * sb:
            act[i] = -1
        if d >= dhi[i] - ACTIVE_TOL * sr:
            act[n + i] = 1
        elif d <= dlo[i] + ACTIVE_TOL * sr:
            act[n + i] = -1
    return act


@njit(cache=True)
def solve_predicted(diag, off, colptr, rows, slot, structural, zindex, position, g, lo, hi, dlo, dhi, act, width,
                    rdiag, roff, corrections):
    """The QP's solution from the working set ``act`` after at most ``corrections`` primal-dual
    corrections (see the module docstring): ``(ok, step, working set, face solves)``."""
    n = g.size
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    tol, dual = PRIMAL_TOL * scale, DUAL_TOL * scale
    seen = np.zeros((corrections + 1, 2 * n), np.int8)
    previous = 2 * n + 1
    step = np.zeros(n)
    for attempt in range(corrections + 1):
        status, step, mult = face_step(diag, off, colptr, rows, slot, structural, zindex, position, g, lo, hi, dlo,
                                       dhi, act, width, rdiag, roff, PRIMAL_TOL, DUAL_TOL)
        if status == 1:
            return True, step, act, attempt + 1
        if status < 0:
            return False, step, act, attempt + 1
        new = act.copy()
        changes = 0
        for k in range(2 * n):
            i = k if k < n else k - n
            if k < n:
                value, upper, lower = step[i], hi[i], lo[i]
            else:
                value = step[i] - (step[i - width] if i >= width else 0.0)
                upper, lower = dhi[i], dlo[i]
            if (act[k] > 0 and mult[k] < -dual) or (act[k] < 0 and mult[k] > dual):
                new[k] = 0
            elif act[k] == 0 and value > upper + tol:
                new[k] = 1
            elif act[k] == 0 and value < lower - tol:
                new[k] = -1
            if new[k] != act[k]:
                changes += 1
        seen[attempt] = act
        if n > SMALL and (changes > previous or changes > DIVERGED * n):
            return False, step, act, attempt + 1  # diverging: more changes than the last correction
        for old in range(attempt + 1):
            same = True
            for k in range(2 * n):
                if seen[old, k] != new[k]:
                    same = False
                    break
            if same:
                return False, step, act, attempt + 1  # cycling
        previous = changes
        act = new
    return False, step, act, corrections + 1


class ActiveSetQP:
    """Exact step QPs on predicted working sets for one block layout (see the module docstring)."""

    def __init__(self, layout: blocks.BlockLayout, width: int):
        self.layout, self.width = layout, width
        F, b = layout.n_followers, layout.block
        self.rdiag = np.empty((F, b, b))
        self.roff = np.empty((layout.n_off, b, b))
        self.active = None  # int8 (2n): +1 upper, -1 lower, 0 inactive; bounds then rate rows
        self.verified = 0  # steps found on a predicted working set
        self.attempts = 0  # face solves (each one block factorization)

    def rate_rows(self, step: np.ndarray) -> np.ndarray:
        """``D step``: each input's change from the step before (the first step: the step itself)."""
        Dstep = step.copy()
        Dstep[self.width:] -= step[:-self.width]
        return Dstep

    def remember(self, step, lo, hi, dlo, dhi) -> None:
        """Predict the next QP's working set from this QP's solution."""
        self.active = predict_active(np.ascontiguousarray(step, dtype=float), lo, hi, dlo, dhi, self.width)

    def solve(self, diag, off, g, lo, hi, dlo, dhi, corrections: int = CORRECTIONS):
        """The QP's solution from the predicted working set, or None (see the class docstring)."""
        if self.active is None:
            return None
        lay = self.layout
        ok, step, act, attempts = solve_predicted(diag, off, lay.colptr, lay.rows, lay.slot, lay.structural,
                                                  lay.zindex, lay.position, g, lo, hi, dlo, dhi, self.active,
                                                  self.width, self.rdiag, self.roff, corrections)
        self.attempts += attempts
        if not ok:
            return None
        self.active = act
        self.verified += 1
        return step


def warm_up() -> None:
    """Compile (or load) the kernels on a two-follower example."""
    lay = blocks.block_layout(3, ((0, 1), (0, 2), (1, 2)), 1)
    b, F = lay.block, lay.n_followers
    n = F * b
    diag = np.tile(np.eye(b) * 4.0, (F, 1, 1))
    off = np.zeros((lay.n_off, b, b))
    ones = np.ones(n)
    act = np.zeros(2 * n, np.int8)
    solve_predicted(diag, off, lay.colptr, lay.rows, lay.slot, lay.structural, lay.zindex, lay.position, ones,
                    -ones, ones, -ones, ones, act, n, np.empty_like(diag), np.empty_like(off), 2)
    predict_active(ones, -ones, ones, -ones, ones, n)
