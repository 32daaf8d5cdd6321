"""The SCP step QP solved exactly on a predicted active set, in block storage
(:mod:`relaxmpc.evaluation.layout`), verified by the QP's optimality conditions.

The step QP is

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi,  Cδ <= u

(D the increment operator: each input's change from the step before; C general rows, e.g. the
linearized constraints of the problem, in CSR). On a working set W (which bounds, rate rows and
general rows hold with equality) the inputs fixed by bounds or by first-step rate rows are
eliminated, and so are the steps tied together by active rate rows: each input coordinate's
steps form a chain, and a group of steps joined by active rows moves as one variable, held by its
first member (:func:`chain_groups`). Every group lies inside one follower's block, so the reduced
Hessian ``K = TᵀHT`` has H's block pattern and one block Cholesky factors it. Active general
rows are then imposed through the Schur complement ``Ĉ K⁻¹ Ĉᵀ`` (one block solve per active
row), so they never change the block pattern. The multipliers of the bounds and rate rows
follow along each chain from the stationarity rows; the step is returned as optimal only if the
inactive constraints hold and every multiplier has its sign, which for a convex QP is
sufficient: it is then the QP's exact solution.

:func:`solve_predicted` drives it: the working set predicted from the previous QP's solution
(the first time: the constraints tight at δ = 0), corrected while the answer is not optimal by
primal-dual active-set steps (wrong-signed multipliers leave, violated constraints enter), and
given up on (the caller solves the QP another way) when a correction repeats a set or changes
more constraints than the one before (measured on the transient family: the corrections that
end optimal change fewer constraints each time; the ones that do not, more).
"""

from __future__ import annotations

import numpy as np

from . import blocks
from .jit import njit

PRIMAL_TOL = 1e-10  # feasibility of the inactive constraints, relative to max(1, |g|_inf)
DUAL_TOL = 1e-10  # multiplier sign tolerance, relative to max(1, |g|_inf)
ACTIVE_TOL = 1e-8  # a constraint this close to its bound at a QP solution is predicted active
CORRECTIONS = 10  # primal-dual corrections of a wrong prediction before giving up ...
DIVERGED = 0.25  # ... or as soon as one changes more constraints than the one before, or than this share of n
SMALL = 64  # (up to this many variables a face solve costs microseconds: only cycling stops the corrections)


@njit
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


@njit
def chain_multipliers(G, act, own, link, width, scale):
    """Multipliers (2n: bounds, then rate rows) of the working set from the stationarity rows
    ``G + Dᵀλ + ν = 0`` (G = Hδ + g + Cᵀμ) along each chain; ``ok`` False when a free group's
    own stationarity fails (a degenerate working set)."""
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


@njit
def _small_cholesky(S, m):
    """In-place lower Cholesky of the leading m x m part of S; False if not positive definite."""
    for j in range(m):
        s = S[j, j]
        for k in range(j):
            s -= S[j, k] * S[j, k]
        if not s > 1e-300:
            return False
        d = np.sqrt(s)
        S[j, j] = d
        for i in range(j + 1, m):
            t = S[i, j]
            for k in range(j):
                t -= S[i, k] * S[j, k]
            S[i, j] = t / d
    return True


@njit
def _small_solve(L, m, x):
    for i in range(m):
        t = x[i]
        for k in range(i):
            t -= L[i, k] * x[k]
        x[i] = t / L[i, i]
    for i in range(m - 1, -1, -1):
        t = x[i]
        for k in range(i + 1, m):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]


@njit
def face_step(diag, off, lay, g, lo, hi, dlo, dhi, act, width, rind, ridx, rdat, ru, ract, rdiag, roff,
              primal_tol, dual_tol):
    """The step QP's solution on the working set (``act``: 2n, +1 upper, -1 lower, 0 inactive,
    bounds on δ then rate rows Dδ; ``ract``: 1 for the active general rows), H in block storage
    (diag, off). ``rdiag``, ``roff`` are work arrays of the same shapes.

    Returns ``(status, step, multipliers (2n), row multipliers)``: status 1 optimal, 0 some
    inactive constraint violated or some multiplier of the wrong sign, -1 degenerate working
    set."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    n = g.size
    F = diag.shape[0]
    b = diag.shape[1]
    w = width
    nr = ru.size
    step = np.zeros(n)
    rmult = np.zeros(nr)
    status, own, value, rep, link = chain_groups(act, lo, hi, dlo, dhi, w)
    if status < 0:
        return -1, step, np.zeros(2 * n), rmult
    # reduced index (in its block) of each variable's representative, -1: fixed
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
                rloc[k, l] = rloc[k, local_of[ri]]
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
    if not blocks.cholesky(rdiag, roff, colptr, rows, slot, size, np.bool_(False)):
        return -1, step, np.zeros(2 * n), rmult
    blocks.solve(rdiag, roff, colptr, rows, size, rhs)
    # active general rows: Schur complement on the reduced factor; a row whose inputs the working
    # set fixes all (a trust region's box active everywhere) has its value fixed, no multiplier of
    # its own (the bounds' carry it) and is only checked, as an inactive row is
    nw = 0
    pinned = np.zeros(nr, np.bool_)
    for r in range(nr):
        if ract[r] != 0:
            free = False
            for t in range(rind[r], rind[r + 1]):
                if rep[ridx[t]] >= 0 and rdat[t] != 0.0:
                    free = True
                    break
            if free:
                nw += 1
            else:
                pinned[r] = True
    wrow = np.empty(nw, np.int64)
    if nw > 0:
        q = 0
        for r in range(nr):
            if ract[r] != 0 and not pinned[r]:
                wrow[q] = r
                q += 1
        Y = np.zeros((nw, F, b))
        rhat = np.zeros(nw)  # the row's right-hand side in the reduced variables
        for q in range(nw):
            r = wrow[q]
            rhat[q] = ru[r]
            for t in range(rind[r], rind[r + 1]):
                c = ridx[t]
                rhat[q] -= rdat[t] * value[c]
                if rep[c] >= 0:
                    k, l = block_of[c], local_of[c]
                    Y[q, k, rloc[k, l]] += rdat[t]
        Chat = Y.copy()
        for q in range(nw):
            blocks.solve(rdiag, roff, colptr, rows, size, Y[q])
        S = np.empty((nw, nw))
        lam = np.empty(nw)
        for p in range(nw):
            acc = -rhat[p]
            for k in range(F):
                for ra in range(size[k]):
                    acc += Chat[p, k, ra] * rhs[k, ra]
            lam[p] = acc
            for q in range(nw):
                acc = 0.0
                for k in range(F):
                    for ra in range(size[k]):
                        acc += Chat[p, k, ra] * Y[q, k, ra]
                S[p, q] = acc
        if not _small_cholesky(S, nw):
            return -1, step, np.zeros(2 * n), rmult
        _small_solve(S, nw, lam)
        for q in range(nw):
            rmult[wrow[q]] = lam[q]
            for k in range(F):
                for ra in range(size[k]):
                    rhs[k, ra] -= lam[q] * Y[q, k, ra]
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
    for q in range(nw):
        r = wrow[q]
        for t in range(rind[r], rind[r + 1]):
            G[ridx[t]] += rmult[r] * rdat[t]
    ok, mult = chain_multipliers(G, act, own, link, w, scale)
    if not ok:
        return -1, step, mult, rmult
    optimal = True
    for k in range(2 * n):
        if (act[k] > 0 and mult[k] < -dual_tol * scale) or (act[k] < 0 and mult[k] > dual_tol * scale):
            optimal = False
    for r in range(nr):
        if ract[r] != 0 and rmult[r] < -dual_tol * scale:
            optimal = False
    tol = primal_tol * scale
    for i in range(n):
        if step[i] > hi[i] + tol or step[i] < lo[i] - tol:
            optimal = False
        d = step[i] - (step[i - w] if i >= w else 0.0)
        if d > dhi[i] + tol or d < dlo[i] - tol:
            optimal = False
    for r in range(nr):
        if (ract[r] == 0 or pinned[r]) and row_value(r, step, rind, ridx, rdat) > ru[r] + tol * max(1.0, abs(ru[r])):
            optimal = False
    return (1 if optimal else 0), step, mult, rmult


@njit
def one_sided_rows(rkind, rindex, m, width, at, rind, ridx, rdat):
    """The one-sided rows ``aᵀδ >= l`` as CSR with columns ``at[i]`` (kinds 0/1 bound ``±δ_i``, 2/3
    rate ``±(Dδ)_i``, 4 general ``-C_q δ``; row r is of kind ``rkind[r]`` on input or row
    ``rindex[r]``), built once per QP so that the QP methods read rows inline: a call per row, with
    its array arguments' reference counts, cost 70 ns, ten times the row's arithmetic."""
    nnz = 0
    for r in range(m):
        nnz += 2 if rkind[r] <= 3 else rind[rindex[r] + 1] - rind[rindex[r]]
    aind = np.empty(m + 1, np.int64)
    aidx = np.empty(nnz, np.int64)
    adat = np.empty(nnz)
    t = 0
    for r in range(m):
        aind[r] = t
        kind, i = rkind[r], rindex[r]
        if kind == 4:
            for k in range(rind[i], rind[i + 1]):
                aidx[t], adat[t] = at[ridx[k]], -rdat[k]
                t += 1
            continue
        sign = 1.0 if kind % 2 == 0 else -1.0
        aidx[t], adat[t] = at[i], sign
        t += 1
        if kind >= 2 and i >= width:
            aidx[t], adat[t] = at[i - width], -sign
            t += 1
    aind[m] = t
    return aind, aidx, adat


@njit
def row_value(r, x, rind, ridx, rdat):
    """``C[r] · x`` for a CSR row."""
    v = 0.0
    for t in range(rind[r], rind[r + 1]):
        v += rdat[t] * x[ridx[t]]
    return v


@njit
def predict_active(step, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, ract):
    """The working set a QP solution points to (2n int8: +1 upper, -1 lower; bounds, then rate
    rows; ``ract`` filled for the general rows): the constraints within ``ACTIVE_TOL``
    (relative) of their bounds."""
    n = step.size
    act = np.zeros(2 * n, np.int8)
    for i in range(n):
        d = step[i] - (step[i - width] if i >= width else 0.0)
        sb = max(1.0, abs(hi[i] - lo[i])) if np.isfinite(hi[i] - lo[i]) else 1.0
        sr = max(1.0, abs(dhi[i] - dlo[i])) if np.isfinite(dhi[i] - dlo[i]) else 1.0
        if step[i] >= hi[i] - ACTIVE_TOL * sb:
            act[i] = 1
        elif step[i] <= lo[i] + ACTIVE_TOL * sb:
            act[i] = -1
        if d >= dhi[i] - ACTIVE_TOL * sr:
            act[n + i] = 1
        elif d <= dlo[i] + ACTIVE_TOL * sr:
            act[n + i] = -1
    for r in range(ru.size):
        ract[r] = 1 if row_value(r, step, rind, ridx, rdat) >= ru[r] - ACTIVE_TOL * max(1.0, abs(ru[r])) else 0
    return act


@njit
def solve_predicted(diag, off, lay, g, lo, hi, dlo, dhi, act, width, rind, ridx, rdat, ru, ract, rdiag, roff,
                    corrections, patient):
    """The QP's solution from the working set (act, ract) after at most ``corrections``
    primal-dual corrections (see the module docstring): ``(ok, step, act, ract, row multipliers,
    face solves)``. ``patient``: keep correcting while the sets do not repeat (the route used
    alone, with nothing to hand over to), instead of stopping at the first sign of divergence."""
    n = g.size
    nr = ru.size
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    tol, dual = PRIMAL_TOL * scale, DUAL_TOL * scale
    seen = np.zeros((corrections + 1, 2 * n + nr), np.int8)
    previous = 2 * n + nr + 1
    step = np.zeros(n)
    rmult = np.zeros(nr)
    act = act.copy()
    ract = ract.copy()
    for attempt in range(corrections + 1):
        status, step, mult, rmult = face_step(diag, off, lay, g, lo, hi, dlo, dhi, act, width, rind, ridx, rdat, ru,
                                              ract, rdiag, roff, PRIMAL_TOL, DUAL_TOL)
        if status == 1:
            return True, step, act, ract, rmult, attempt + 1
        if status < 0:
            return False, step, act, ract, rmult, attempt + 1
        new = act.copy()
        rnew = ract.copy()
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
        for r in range(nr):
            if ract[r] != 0 and rmult[r] < -dual:
                rnew[r] = 0
            elif ract[r] == 0 and row_value(r, step, rind, ridx, rdat) > ru[r] + tol * max(1.0, abs(ru[r])):
                rnew[r] = 1
            if rnew[r] != ract[r]:
                changes += 1
        seen[attempt, :2 * n] = act
        seen[attempt, 2 * n:] = ract
        if not patient and n > SMALL and (changes > previous or changes > DIVERGED * n):
            return False, step, act, ract, rmult, attempt + 1  # diverging: more changes than the last correction
        for old in range(attempt + 1):
            same = True
            for k in range(2 * n):
                if seen[old, k] != new[k]:
                    same = False
                    break
            if same:
                for r in range(nr):
                    if seen[old, 2 * n + r] != rnew[r]:
                        same = False
                        break
            if same:
                return False, step, act, ract, rmult, attempt + 1  # cycling
        previous = changes
        act = new
        ract = rnew
    return False, step, act, ract, rmult, corrections + 1
