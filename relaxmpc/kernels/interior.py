"""A compiled primal-dual interior-point method (Mehrotra predictor-corrector) for the SCP step QP
in block storage (:mod:`relaxmpc.evaluation.layout`):

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi,  Cδ <= u        (H positive definite)

with D the increment operator and C general rows; or, with a finite penalty μ, the rows soft:
``Cδ - t <= u``, ``t >= 0`` at the cost ``Σ μ t + ½ ε t²`` (ε the step QP's slack curvature,
:attr:`relaxmpc.qp.StepQP.slack_curvature`). Every finite bound is a one-sided row
``aᵀδ >= l`` with a slack and a multiplier. Each iteration solves
``(H + AᵀΣA) Δδ = r``: the bounds and the rate rows only add to the diagonal blocks (D links an
input to the same input one step before), so that part is one block Cholesky on H's pattern;
the general rows enter by the Woodbury identity, one block solve per row and a small dense
Cholesky, so they never change the pattern. A soft row's slack t is eliminated per row: its two
one-sided rows (weights σ, σ_t) and its curvature ε act on δ as one row of weight
``σ (σ_t + ε) / (σ + σ_t + ε)``.

Why not PIQP (which the default route falls back to when the compiled methods fail): on the
transient family's step QPs PIQP takes 11-15 iterations at 0.5-0.75 ms each for N = 50 (its
general sparse LDLᵀ, setup and Python round trip); the same iterations here cost one block
factorization each (~0.1 ms).
"""

from __future__ import annotations

import numpy as np

from . import blocks
from .activeset import _small_cholesky, _small_solve, one_sided_rows
from .jit import njit
from .soft import VIOLATED, polish_soft

TOL = 1e-9  # residuals and complementarity, relative to the data's scale
MAX_ITERATIONS = 60
STALL = 1e-7  # below this error, three iterations without halving it end the method (rounding level)
LOOSE, TIGHT = 1e-6, 1e-9  # the tolerances of the polished and the plain solution
REFINEMENTS = 3  # iterative refinements of a soft QP's Newton step
POLISHED = 3  # status: a soft QP's exact solution, polished from an iterate's classification


@njit
def _t_coef(p, st, w, rpt, dst_a, dw_a, sigma, mu, phase):
    """``(cc_t - w rpt) / st`` of a soft row's ``t >= 0`` (its dw = this - (w / st) dt)."""
    cc = -st[p] * w[p]
    if phase == 1:
        cc += sigma * mu - dst_a[p] * dw_a[p]
    return (cc - w[p] * rpt[p]) / st[p]


@njit
def _max_step(s, ds, fraction):
    a = 1.0
    for i in range(s.size):
        if ds[i] < 0.0:
            a = min(a, -fraction * s[i] / ds[i])
    return a


@njit
def _solve_reduced(kdiag, koff, colptr, rows, size, rhs, ng, rindex, first_general, rind, ridx, rdat, block_of,
                   local_of, M, cw, Y):
    """``rhs <- (K + CᵀΣC)⁻¹ rhs`` from K's block factor and the Woodbury data (Y = K⁻¹Cᵀ, M's factor)."""
    F, b = rhs.shape[0], rhs.shape[1]
    blocks.solve(kdiag, koff, colptr, rows, size, rhs)
    if ng > 0:
        for p in range(ng):
            row = rindex[first_general + p]
            acc = 0.0
            for t in range(rind[row], rind[row + 1]):
                c = ridx[t]
                acc += rdat[t] * rhs[block_of[c], local_of[c]]
            cw[p] = acc
        _small_solve(M, ng, cw)
        for p in range(ng):
            for k in range(F):
                for l in range(b):
                    rhs[k, l] -= cw[p] * Y[p, k, l]


@njit
def _refine(diag, off, colptr, rows, structural, zindex, aind, aidx, adat, sig, m, target, dx, work, kdiag, koff,
            size, ng, rindex, first_general, rind, ridx, rdat, block_of, local_of, M, cw, Y, xb, Hx, flat):
    """One step of iterative refinement of ``(H + AᵀΣA) dx = target``: the residual, computed
    from H and the rows themselves, solved with the same factor and added to dx. Whether it
    changed dx (False: the residual is at rounding level). ``work``, ``xb``, ``Hx`` (block
    shaped) and ``flat`` (n) are work arrays."""
    F, b = target.shape[0], target.shape[1]
    for k in range(F):
        for l in range(b):
            xb[k, l] = dx[zindex[k, l]]
    blocks.product(diag, off, colptr, rows, structural, xb, Hx)
    flat[:] = 0.0
    for r in range(m):
        v = 0.0
        for t in range(aind[r], aind[r + 1]):
            v += adat[t] * dx[aidx[t]]
        v *= sig[r]
        for t in range(aind[r], aind[r + 1]):
            flat[aidx[t]] += v * adat[t]
    big, worst = 0.0, 0.0
    for k in range(F):
        for l in range(b):
            i = zindex[k, l]
            work[k, l] = target[k, l] - Hx[k, l] - flat[i]
            worst = max(worst, abs(work[k, l]))
            big = max(big, abs(target[k, l]), abs(Hx[k, l]))
    if worst <= 1e-14 * big:
        return False
    _solve_reduced(kdiag, koff, colptr, rows, size, work, ng, rindex, first_general, rind, ridx, rdat, block_of,
                   local_of, M, cw, Y)
    for k in range(F):
        for l in range(b):
            dx[zindex[k, l]] += work[k, l]
    return True


@njit
def _classify(m, first_general, soft, penalty, s, y, st, w, rkind, rindex, n, act, ract, unit, scale_c):
    """Mark in ``act``, ``ract`` the rows whose slack is below their multiplier (the active set the
    iterate points to) and the soft rows whose t is above its multiplier over ``max(1, penalty)``
    (``VIOLATED``). Soft rows: each slack in its row's units (``unit``: the bound's interval, or
    the row's reach over the box) against its multiplier on g's scale ``scale_c`` (and t's
    multiplier as a fraction of μ), so that neither a small trust region nor a large μ decides."""
    act[:] = 0
    ract[:] = 0
    for r in range(m):
        # t against its multiplier w as a fraction of the penalty (w in [0, μ]; unscaled, a
        # large μ hid positive slacks behind multipliers still far from zero at the loose tolerance)
        if r >= first_general and soft and st[r - first_general] * max(1.0, penalty) > w[r - first_general] * unit[r]:
            ract[rindex[r]] = VIOLATED
        elif (s[r] * scale_c < y[r] * unit[r]) if soft else (s[r] < y[r]):
            kind, i = rkind[r], rindex[r]
            if kind == 4:
                ract[i] = 1
            elif kind == 0:
                act[i] = -1
            elif kind == 1:
                act[i] = 1
            elif kind == 2:
                act[n + i] = -1
            else:
                act[n + i] = 1


@njit
def solve_qp(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, kdiag, koff, tol, max_iterations,
             penalty, eps, rdiag, roff, polish):
    """Returns ``(status, δ, act, ract, iterations, row multipliers, face solves)``: status 1
    solved to ``tol`` (the largest of the residuals and the mean complementarity, relative to the
    data's scale), 2 stalled at rounding level before ``tol``, 0 iteration limit, -1 a failed
    factorization, ``POLISHED`` (below). ``act`` (2n: +1 upper, -1 lower; bounds then rate rows)
    and ``ract`` (general rows) mark the rows whose slack is below their multiplier: the active
    set the iterate points to; a soft row (``penalty`` finite, slack curvature ``eps``) whose t
    is above its multiplier over ``max(1, penalty)`` is ``VIOLATED``. ``kdiag``, ``koff`` (and
    ``rdiag``, ``roff``) are work arrays shaped like ``diag``, ``off``.

    ``polish`` (soft rows): from the first iterate within ``LOOSE`` on, every iterate's
    classification is polished to the penalty QP's exact solution (:func:`polish_soft`) until
    one succeeds, which is returned with status ``POLISHED``, its row multipliers and the face
    solves spent. A soft QP's scales need care once μ has grown (1e4-1e7 on infeasible states):
    the residuals are on μ's scale while some bounds' multipliers are of g's size, and the
    block factorization's weights span 20 orders of magnitude. So its complementarity is
    measured on g's scale (``scale_c``), its Newton steps are refined (:func:`_refine`: their
    residual had grown from 1e-16 to 1e-6 of μ's scale), and its classification reads each
    slack in its row's units. On the bearing cone's penalty QPs at μ = 6e6 an iterate 3 to 7
    past the first within ``LOOSE`` polishes; before these, neither run's end point did."""
    soft = penalty < np.inf
    if not soft:
        eps = 0.0
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    n = g.size
    F, b = diag.shape[0], diag.shape[1]
    wd = width
    nr = ru.size
    size = np.full(F, b, np.int64)
    # the one-sided rows with a finite bound
    cap = 4 * n + nr
    rkind = np.empty(cap, np.int64)
    rindex = np.empty(cap, np.int64)
    low = np.empty(cap)
    floor = np.empty(cap)  # the starting slack's floor: a quarter of the row's interval, at least 1e-4
    m = 0
    for i in range(n):
        wb = hi[i] - lo[i]
        wr = dhi[i] - dlo[i]
        for kind, bound, span in ((0, lo[i], wb), (1, -hi[i], wb), (2, dlo[i], wr), (3, -dhi[i], wr)):
            if np.isfinite(bound):
                rkind[m], rindex[m], low[m] = kind, i, bound
                floor[m] = max(1e-4, 0.25 * span) if np.isfinite(span) else 1.0
                m += 1
    first_general = m
    for q in range(nr):
        if np.isfinite(ru[q]):
            rkind[m], rindex[m], low[m], floor[m] = 4, q, -ru[q], 1e-2
            m += 1
    ng = m - first_general
    aind, aidx, adat = one_sided_rows(rkind, rindex, m, width, np.arange(n), rind, ridx, rdat)
    # a soft row's slack t (row r = first_general + p), the slack and multiplier of t >= 0
    ns = ng if soft else 0
    tv = np.zeros(ns)
    st = np.empty(ns)
    w = np.empty(ns)
    rt = np.empty(ns)  # t's stationarity residual: μ + ε t - y - w
    rpt = np.empty(ns)  # t - st
    sgt = np.empty(ns)
    dt = np.empty(ns)
    dst = np.empty(ns)
    dw = np.empty(ns)
    dst_a = np.empty(ns)
    dw_a = np.empty(ns)
    x = np.zeros(n)
    act = np.zeros(2 * n, np.int8)
    ract = np.zeros(nr, np.int8)
    if m == 0:  # unconstrained
        kdiag[:] = diag
        koff[:] = off
        if not blocks.cholesky(kdiag, koff, colptr, rows, slot, size, np.bool_(False)):
            return -1, x, act, ract, 0, np.zeros(nr), 0
        rhs = np.empty((F, b))
        for k in range(F):
            for l in range(b):
                rhs[k, l] = -g[zindex[k, l]]
        blocks.solve(kdiag, koff, colptr, rows, size, rhs)
        for k in range(F):
            for l in range(b):
                x[zindex[k, l]] = rhs[k, l]
        return 1, x, act, ract, 0, np.zeros(nr), 0
    scale_g = 1.0
    for i in range(n):
        scale_g = max(scale_g, abs(g[i]))
    scale_b = 1.0
    for r in range(m):
        scale_b = max(scale_b, abs(low[r]))
    # the complementarity's scale: g's (a soft row's μ would let bounds whose multipliers are of
    # g's size look converged while their slacks and multipliers still point both ways)
    scale_c = scale_g
    unit = np.ones(m)  # each row's units (soft QPs' classification)
    if soft:
        reach = 0.0
        for i in range(n):
            if np.isfinite(hi[i] - lo[i]):
                reach = max(reach, hi[i] - lo[i])
        reach = reach if reach > 0.0 else 1.0
        for r in range(m):
            kind, i = rkind[r], rindex[r]
            span = (hi[i] - lo[i]) if kind <= 1 else ((dhi[i] - dlo[i]) if kind <= 3 else np.inf)
            if kind == 4:
                largest = 0.0
                for t in range(rind[i], rind[i + 1]):
                    largest = max(largest, abs(rdat[t]))
                span = largest * reach
            unit[r] = span if np.isfinite(span) and span > 0.0 else reach
    s = np.empty(m)
    y = np.ones(m)
    for r in range(m):
        s[r] = max(-low[r], floor[r])  # x = 0: slack a·0 - l, kept away from zero
    for p in range(ns):  # t starts where the row holds with room; y + w = μ
        r = first_general + p
        tv[p] = max(0.0, low[r]) + floor[r]
        s[r] = max(tv[p] - low[r], floor[r])
        st[p] = tv[p]
        y[r] = min(1.0, 0.5 * penalty)
        w[p] = max(penalty - y[r], 0.5 * penalty)
        scale_g = max(scale_g, penalty)
    xb = np.empty((F, b))
    Hx = np.empty((F, b))
    rd = np.empty(n)
    rp = np.empty(m)
    sig = np.empty(m)
    At = np.empty(n)
    rhs = np.empty((F, b))
    dx = np.empty(n)
    dAx = np.empty(m)
    ds = np.empty(m)
    dy = np.empty(m)
    ds_a = np.empty(m)
    dy_a = np.empty(m)
    # Woodbury data of the general rows
    Y = np.empty((ng, F, b))
    target = np.empty((F, b))
    M = np.empty((ng, ng))
    cw = np.empty(ng)
    sigma = 0.0
    best = np.inf
    stalled = 0
    status = 0
    it = 0
    attempting = False
    faces = 0
    for it in range(max_iterations):  # noqa: B007 - the count is returned
        for k in range(F):
            for l in range(b):
                xb[k, l] = x[zindex[k, l]]
        blocks.product(diag, off, colptr, rows, structural, xb, Hx)
        At[:] = 0.0
        for r in range(m):
            for t in range(aind[r], aind[r + 1]):
                At[aidx[t]] += y[r] * adat[t]
        res_d = 0.0
        for k in range(F):
            for l in range(b):
                i = zindex[k, l]
                rd[i] = Hx[k, l] + g[i] - At[i]
                res_d = max(res_d, abs(rd[i]))
        res_p = 0.0
        mu = 0.0
        for r in range(m):
            v = 0.0
            for t in range(aind[r], aind[r + 1]):
                v += adat[t] * x[aidx[t]]
            rp[r] = v - low[r] - s[r]
            mu += s[r] * y[r]
        for p in range(ns):
            r = first_general + p
            rp[r] += tv[p]
            rpt[p] = tv[p] - st[p]
            rt[p] = penalty + eps * tv[p] - y[r] - w[p]
            res_p = max(res_p, abs(rpt[p]))
            res_d = max(res_d, abs(rt[p]))
            mu += st[p] * w[p]
        for r in range(m):
            res_p = max(res_p, abs(rp[r]))
        mu /= m + ns
        err = max(res_d / scale_g, res_p / scale_b, mu / (scale_c if soft else scale_g))
        if polish and soft and (attempting or err <= LOOSE):
            attempting = True
            _classify(m, first_general, soft, penalty, s, y, st, w, rkind, rindex, n, act, ract, unit, scale_c)
            ok, step, act2, ract2, rmult, f = polish_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat,
                                                          ru, act, ract, rdiag, roff, penalty, eps, x)
            faces += f
            if ok:
                return POLISHED, step, act2, ract2, it, rmult, faces
        if err <= tol:
            status = 1
            break
        if err < 0.5 * best:
            best, stalled = err, 0
        else:
            stalled += 1
        if stalled >= 3 and best <= STALL:
            status = 2
            break
        for r in range(m):
            sig[r] = y[r] / s[r]
        for p in range(ns):  # the row's weight on δ once t is eliminated
            r = first_general + p
            sgt[p] = w[p] / st[p] + eps
            sig[r] = sig[r] * sgt[p] / (sig[r] + sgt[p])
        kdiag[:] = diag
        koff[:] = off
        for r in range(first_general):
            kind, i = rkind[r], rindex[r]
            kk, a = block_of[i], local_of[i]
            kdiag[kk, a, a] += sig[r]
            if kind >= 2 and i >= wd:
                a2 = local_of[i - wd]
                kdiag[kk, a2, a2] += sig[r]
                kdiag[kk, a, a2] -= sig[r]
                kdiag[kk, a2, a] -= sig[r]
        # a pivot lost to cancellation (huge weights of nearly active rows) is made infinite:
        # that direction is then fixed, as the row's activity asks (Wright's treatment)
        if not blocks.cholesky(kdiag, koff, colptr, rows, slot, size, np.bool_(True)):
            status = -1
            break
        if ng > 0:  # Woodbury: (K + CᵀΣC)⁻¹ = K⁻¹ - Y (Σ⁻¹ + C Y)⁻¹ Yᵀ, Y = K⁻¹Cᵀ
            for q in range(ng):
                Y[q] = 0.0
                row = rindex[first_general + q]
                for t in range(rind[row], rind[row + 1]):
                    c = ridx[t]
                    Y[q, block_of[c], local_of[c]] += rdat[t]
                blocks.solve(kdiag, koff, colptr, rows, size, Y[q])
            for p in range(ng):
                rp_ = rindex[first_general + p]
                for q in range(ng):
                    acc = 0.0
                    for t in range(rind[rp_], rind[rp_ + 1]):
                        c = ridx[t]
                        acc += rdat[t] * Y[q, block_of[c], local_of[c]]
                    M[p, q] = acc
                M[p, p] += 1.0 / sig[first_general + p]
            if not _small_cholesky(M, ng):
                status = -1
                break
        for phase in range(2):
            At[:] = 0.0
            for r in range(m):
                cc = -s[r] * y[r]
                if phase == 1:
                    cc += sigma * mu - ds_a[r] * dy_a[r]
                # dy = (cc - y (dAx + rp)) / s; stationarity: (H + AᵀΣA) dx = -rd + Aᵀ(cc/s - y rp / s)
                h = (cc - y[r] * rp[r]) / s[r]
                if r >= first_general and soft:
                    p = r - first_general
                    sy = y[r] / s[r]
                    h = (sgt[p] * h - sy * (_t_coef(p, st, w, rpt, dst_a, dw_a, sigma, mu, phase) - rt[p])) / \
                        (sy + sgt[p])
                for t in range(aind[r], aind[r + 1]):
                    At[aidx[t]] += h * adat[t]
            for k in range(F):
                for l in range(b):
                    i = zindex[k, l]
                    rhs[k, l] = -rd[i] + At[i]
            if soft:
                target[:] = rhs
            _solve_reduced(kdiag, koff, colptr, rows, size, rhs, ng, rindex, first_general, rind, ridx, rdat,
                           block_of, local_of, M, cw, Y)
            for k in range(F):
                for l in range(b):
                    dx[zindex[k, l]] = rhs[k, l]
            if soft:  # μ's scale: rounding in the factor grows with the weights, and is refined away
                for _ in range(REFINEMENTS):
                    if not _refine(diag, off, colptr, rows, structural, zindex, aind, aidx, adat, sig, m, target,
                                   dx, rhs, kdiag, koff, size, ng, rindex, first_general, rind, ridx, rdat, block_of,
                                   local_of, M, cw, Y, xb, Hx, At):  # (At is free until the next phase)
                        break
            for r in range(m):
                cc = -s[r] * y[r]
                if phase == 1:
                    cc += sigma * mu - ds_a[r] * dy_a[r]
                v = 0.0
                for t in range(aind[r], aind[r + 1]):
                    v += adat[t] * dx[aidx[t]]
                dAx[r] = v
                if r >= first_general and soft:
                    p = r - first_general
                    sy = y[r] / s[r]
                    h = (cc - y[r] * rp[r]) / s[r]
                    ht = _t_coef(p, st, w, rpt, dst_a, dw_a, sigma, mu, phase)
                    dt[p] = (h + ht - rt[p] - sy * dAx[r]) / (sy + sgt[p])
                    dAx[r] += dt[p]
                    dst[p] = dt[p] + rpt[p]
                    dw[p] = ht - (w[p] / st[p]) * dt[p]
                ds[r] = dAx[r] + rp[r]
                dy[r] = (cc - y[r] * ds[r]) / s[r]
            a_p = min(_max_step(s, ds, 1.0), _max_step(st, dst, 1.0))
            a_d = min(_max_step(y, dy, 1.0), _max_step(w, dw, 1.0))
            if phase == 0:
                mu_aff = 0.0
                for r in range(m):
                    mu_aff += (s[r] + a_p * ds[r]) * (y[r] + a_d * dy[r])
                for p in range(ns):
                    mu_aff += (st[p] + a_p * dst[p]) * (w[p] + a_d * dw[p])
                mu_aff /= m + ns
                sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
                for r in range(m):
                    ds_a[r], dy_a[r] = ds[r], dy[r]
                for p in range(ns):
                    dst_a[p], dw_a[p] = dst[p], dw[p]
        a_p = min(_max_step(s, ds, 0.995), _max_step(st, dst, 0.995))
        a_d = min(_max_step(y, dy, 0.995), _max_step(w, dw, 0.995))
        for i in range(n):
            x[i] += a_p * dx[i]
        for r in range(m):
            s[r] += a_p * ds[r]
            y[r] += a_d * dy[r]
        for p in range(ns):
            tv[p] += a_p * dt[p]
            st[p] += a_p * dst[p]
            w[p] += a_d * dw[p]
    _classify(m, first_general, soft, penalty, s, y, st, w, rkind, rindex, n, act, ract, unit, scale_c)
    return status, x, act, ract, it, np.zeros(nr), faces
