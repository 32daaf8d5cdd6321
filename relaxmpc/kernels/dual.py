"""The Goldfarb-Idnani dual active-set method for small dense step QPs, compiled:

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi,  Cδ <= u    (H = L Lᵀ positive definite)

From the unconstrained minimizer it adds the most violated constraint at a time (dropping the
ones whose multipliers would change sign), keeping ``J = L⁻ᵀ Q`` and the triangular R of the
active normals up to date with Givens rotations, so every iterate is the exact optimum of the QP
on its active set and the last one is the QP's solution (Goldfarb and Idnani, Math. Prog. 27,
1983; the method of quadprog, and in least-distance form of DAQP).

Why not DAQP itself (the dense route ``daqp``): it cannot be called from compiled code,
and the compiled SCP loop at N = 3 spent 60 % of its time in the primal-dual active-set
corrections that this replaces for small problems.
"""

from __future__ import annotations

import numpy as np

from .activeset import one_sided_rows
from .jit import njit

TOL = 1e-12  # a constraint violated by less (relative to the data's scale) counts as satisfied
MAX_ITERATIONS_PER_ROW = 4


@njit
def _givens(a, b):
    """(c, s) with [c s; -s c] [a; b] = [r; 0]."""
    if b == 0.0:
        return 1.0, 0.0
    h = np.sqrt(a * a + b * b)
    return a / h, b / h


@njit
def solve_dense(L, gs, lo, hi, dlo, dhi, width, at, rind, ridx, rdat, ru):
    """``(ok, δ, active rows, multipliers)``: H = L Lᵀ (L lower triangular, n x n) and the
    gradient ``gs`` in the solver's coordinates, where z-order variable i is ``at[i]``; δ is
    returned in z order, ``active`` (4n + rows, int8) marks the rows active at the solution (see
    :func:`_normal`) and ``multipliers`` their values. ok is False on an iteration limit, an
    infeasible QP or a numerical breakdown (the caller then uses another method)."""
    g = gs
    n = g.size
    nr = ru.size
    m = 4 * n + nr
    bound = np.empty(m)
    for i in range(n):
        bound[i], bound[n + i] = lo[i], -hi[i]
        bound[2 * n + i], bound[3 * n + i] = dlo[i], -dhi[i]
    for q in range(nr):
        bound[4 * n + q] = -ru[q]
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    for r in range(m):
        if np.isfinite(bound[r]):
            scale = max(scale, abs(bound[r]))
    tol = TOL * scale
    # the normals (δ·normal >= bound) in the solver's coordinates: rows 0..n-1 δ_i >= lo_i, n..2n-1
    # -δ_i >= -hi_i, 2n..3n-1 (Dδ)_i >= dlo_i, 3n..4n-1 -(Dδ)_i >= -dhi_i, 4n.. -C_q δ >= -u_q
    rkind = np.empty(m, np.int64)
    rindex = np.empty(m, np.int64)
    for r in range(m):
        rkind[r], rindex[r] = (r // n, r % n) if r < 4 * n else (4, r - 4 * n)
    nind, nidx, ndat = one_sided_rows(rkind, rindex, m, width, at, rind, ridx, rdat)
    # J = L⁻ᵀ, kept transposed (row k of JT is column k of J): JT = L⁻¹, lower triangular
    JT = np.zeros((n, n))
    for c in range(n):
        for i in range(c, n):
            s = 1.0 if i == c else 0.0
            for k in range(c, i):
                s -= L[i, k] * JT[k, c]
            JT[i, c] = s / L[i, i]
    x = np.empty(n)
    y = np.empty(n)
    for i in range(n):
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    R = np.zeros((n, n))
    active = np.empty(n, np.int64)  # the active rows, in R's column order
    u = np.zeros(n + 1)  # their multipliers (u[q]: the row being added)
    q = 0
    normal = np.empty(n)
    d = np.empty(n)
    z = np.empty(n)
    rr = np.empty(n)
    is_active = np.zeros(m, np.bool_)
    for _ in range(MAX_ITERATIONS_PER_ROW * m):
        # the most violated row
        p, worst = -1, -tol
        for r in range(m):
            if is_active[r] or not np.isfinite(bound[r]):
                continue
            s = -bound[r]
            for k in range(nind[r], nind[r + 1]):
                s += ndat[k] * x[nidx[k]]
            if s < worst:
                p, worst = r, s
        if p < 0:
            flags = np.zeros(m, np.int8)
            mult = np.zeros(m)
            for k in range(q):
                flags[active[k]] = 1
                mult[active[k]] = u[k]
            out = np.empty(n)
            for i in range(n):
                out[i] = x[at[i]]
            return True, out, flags, mult
        normal[:] = 0.0
        for k in range(nind[p], nind[p + 1]):
            normal[nidx[k]] += ndat[k]
        u[q] = 0.0
        while True:
            # d = Jᵀ n_p; z = J[:, q:] d[q:]; rr = R⁻¹ d[:q]
            for k in range(n):
                acc = 0.0
                for j in range(nind[p], nind[p + 1]):
                    acc += JT[k, nidx[j]] * ndat[j]
                d[k] = acc
            z[:] = 0.0
            for k in range(q, n):
                dk = d[k]
                if dk != 0.0:
                    for i in range(n):
                        z[i] += dk * JT[k, i]
            for k in range(q - 1, -1, -1):
                s = d[k]
                for j in range(k + 1, q):
                    s -= R[k, j] * rr[j]
                rr[k] = s / R[k, k]
            # partial (dual) step limit and full step
            t1, drop = np.inf, -1
            for k in range(q):
                if rr[k] > 0.0 and u[k] / rr[k] < t1:
                    t1, drop = u[k] / rr[k], k
            zn, dn = 0.0, 0.0
            for i in range(n):
                zn += z[i] * normal[i]
                dn += d[i] * d[i]
            s_p = -bound[p]
            for k in range(nind[p], nind[p + 1]):
                s_p += ndat[k] * x[nidx[k]]
            t2 = -s_p / zn if zn > 1e-12 * dn else np.inf
            if t1 == np.inf and t2 == np.inf:
                return False, x, np.zeros(m, np.int8), np.zeros(m)  # an infeasible QP
            t = min(t1, t2)
            if t2 < np.inf:
                for i in range(n):
                    x[i] += t * z[i]
            for k in range(q):
                u[k] -= t * rr[k]
            u[q] += t
            if t == t2:  # full step: add p, rotating d[q:] onto d[q]
                for k in range(n - 1, q, -1):
                    c, s = _givens(d[k - 1], d[k])
                    d[k - 1] = c * d[k - 1] + s * d[k]
                    d[k] = 0.0
                    for i in range(n):
                        a, b = JT[k - 1, i], JT[k, i]
                        JT[k - 1, i] = c * a + s * b
                        JT[k, i] = -s * a + c * b
                for k in range(q + 1):
                    R[k, q] = d[k]
                active[q] = p
                is_active[p] = True
                q += 1
                u[q] = 0.0
                break
            # partial step: drop the row `drop` and retry p with the smaller active set
            is_active[active[drop]] = False
            for k in range(drop, q - 1):
                active[k] = active[k + 1]
                u[k] = u[k + 1]
                for i in range(q):
                    R[i, k] = R[i, k + 1]
            u[q - 1] = u[q]
            for i in range(q):
                R[i, q - 1] = 0.0
            q -= 1
            for k in range(drop, q):  # R is upper Hessenberg from column `drop`: rotate back
                c, s = _givens(R[k, k], R[k + 1, k])
                for j in range(k, q):
                    a, b = R[k, j], R[k + 1, j]
                    R[k, j] = c * a + s * b
                    R[k + 1, j] = -s * a + c * b
                for i in range(n):
                    a, b = JT[k, i], JT[k + 1, i]
                    JT[k, i] = c * a + s * b
                    JT[k + 1, i] = -s * a + c * b
    return False, x, np.zeros(m, np.int8), np.zeros(m)
