"""A compiled primal-dual interior-point method (Mehrotra predictor-corrector) for the SCP step QP
in block storage (:mod:`relaxmpc.kernels.blocks`):

    min gᵀδ + ½ δᵀHδ   s.t.  lo <= δ <= hi,  dlo <= Dδ <= dhi        (H positive definite)

with D the increment operator. Each iteration solves ``(H + AᵀΣA) Δδ = r`` for A = [I; D]; since
D only links an input to the same input one step before, AᵀΣA lies in the diagonal blocks, so
every iteration is one block Cholesky on H's pattern.

Why not PIQP (which the step falls back to when this fails): on the transient family's step QPs
PIQP takes 11-15 iterations at 0.5-0.75 ms each for N = 50 (its general sparse LDLᵀ, setup and
Python round trip); the same iterations here cost one block factorization each (~0.1 ms).
"""

from __future__ import annotations

import numpy as np

from . import blocks
from .distance import njit

TOL = 1e-9  # residuals and complementarity, relative to the data's scale
MAX_ITERATIONS = 60
STALL = 1e-7  # below this error, three iterations without halving it end the method (rounding level)


@njit(cache=True)
def _rows(x, width, out):
    """``out[:n] = x``, ``out[n:] = D x``."""
    n = x.size
    for i in range(n):
        out[i] = x[i]
        out[n + i] = x[i] - (x[i - width] if i >= width else 0.0)


@njit(cache=True)
def _rows_t(y, width, out):
    """``out = Aᵀ y`` for A = [I; D]."""
    n = out.size
    for i in range(n):
        out[i] = y[i] + y[n + i]
        if i + width < n:
            out[i] -= y[n + i + width]


@njit(cache=True)
def _max_step(s, ds, fraction):
    a = 1.0
    for i in range(s.size):
        if ds[i] < 0.0:
            a = min(a, -fraction * s[i] / ds[i])
    return a


@njit(cache=True)
def solve_qp(diag, off, colptr, rows, slot, structural, zindex, position, g, lo, hi, dlo, dhi, width,
             kdiag, koff, tol, max_iterations):
    """Returns ``(status, δ, active, iterations)``: status 1 solved to ``tol`` (the largest of the
    residuals and the mean complementarity, relative to the data's scale), 2 stalled at rounding
    level before ``tol`` (below ``STALL``, three iterations without halving the error), 0
    iteration limit, -1 a failed factorization. ``active`` (2n, int8: +1 upper, -1 lower) are the
    rows whose slack is below their multiplier (the active set the iterate points to).
    ``kdiag``, ``koff`` are work arrays shaped like ``diag``, ``off``."""
    n = g.size
    m = 2 * n
    F = diag.shape[0]
    b = diag.shape[1]
    w = width
    size = np.full(F, b, np.int64)
    low = np.empty(m)
    up = np.empty(m)
    for i in range(n):
        low[i], up[i] = lo[i], hi[i]
        low[n + i], up[n + i] = dlo[i], dhi[i]
    scale_g = 1.0
    for i in range(n):
        scale_g = max(scale_g, abs(g[i]))
    scale_b = 1.0
    for r in range(m):
        scale_b = max(scale_b, abs(low[r]), abs(up[r]))
    x = np.zeros(n)
    Ax = np.zeros(m)
    sl = np.empty(m)
    su = np.empty(m)
    yl = np.empty(m)
    yu = np.empty(m)
    for r in range(m):
        width_r = up[r] - low[r]
        floor = max(1e-4, 0.25 * width_r)
        sl[r] = max(Ax[r] - low[r], floor)
        su[r] = max(up[r] - Ax[r], floor)
        yl[r] = 1.0
        yu[r] = 1.0
    xb = np.empty((F, b))
    Hx = np.empty((F, b))
    rd = np.empty(n)
    rpl = np.empty(m)
    rpu = np.empty(m)
    sig = np.empty(m)
    t = np.empty(m)
    At = np.empty(n)
    rhs = np.empty((F, b))
    dx = np.empty(n)
    dAx = np.empty(m)
    dsl = np.empty(m)
    dsu = np.empty(m)
    dyl = np.empty(m)
    dyu = np.empty(m)
    dsl_a = np.empty(m)
    dsu_a = np.empty(m)
    dyl_a = np.empty(m)
    dyu_a = np.empty(m)
    sigma = 0.0
    best = np.inf
    stalled = 0
    status = 0
    it = 0
    for it in range(max_iterations):  # noqa: B007 - the count is returned
        # residuals
        for k in range(F):
            for l in range(b):
                xb[k, l] = x[zindex[k, l]]
        blocks.product(diag, off, colptr, rows, structural, xb, Hx)
        for r in range(m):
            t[r] = yl[r] - yu[r]
        _rows_t(t, w, At)
        res_d = 0.0
        for k in range(F):
            for l in range(b):
                i = zindex[k, l]
                rd[i] = Hx[k, l] + g[i] - At[i]
                res_d = max(res_d, abs(rd[i]))
        res_p = 0.0
        mu = 0.0
        for r in range(m):
            rpl[r] = Ax[r] - low[r] - sl[r]
            rpu[r] = up[r] - Ax[r] - su[r]
            res_p = max(res_p, abs(rpl[r]), abs(rpu[r]))
            mu += sl[r] * yl[r] + su[r] * yu[r]
        mu /= 2 * m
        err = max(res_d / scale_g, res_p / scale_b, mu / scale_g)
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
        # the reduced matrix H + AᵀΣA (diagonal blocks only change)
        for r in range(m):
            sig[r] = yl[r] / sl[r] + yu[r] / su[r]
        kdiag[:] = diag
        koff[:] = off
        for i in range(n):
            j, rest = i // w, i % w
            kk, d = position[rest // 2], rest % 2
            a = 2 * j + d
            kdiag[kk, a, a] += sig[i] + sig[n + i]
            if j >= 1:
                kdiag[kk, a - 2, a - 2] += sig[n + i]
                kdiag[kk, a, a - 2] -= sig[n + i]
                kdiag[kk, a - 2, a] -= sig[n + i]
        # a pivot lost to cancellation (huge weights of nearly active rows) is made infinite:
        # that direction is then fixed, as the row's activity asks (Wright's treatment)
        if not blocks.cholesky(kdiag, koff, colptr, rows, slot, size, True):
            status = -1
            break
        # predictor (sigma = 0), then corrector, on the same factor
        for phase in range(2):
            for r in range(m):
                if phase == 0:
                    cl = -sl[r] * yl[r]
                    cu = -su[r] * yu[r]
                else:
                    cl = -sl[r] * yl[r] + sigma * mu - dsl_a[r] * dyl_a[r]
                    cu = -su[r] * yu[r] + sigma * mu - dsu_a[r] * dyu_a[r]
                # dyl = (cl - yl (dAx + rpl)) / sl ; dyu = (cu - yu (-dAx + rpu)) / su
                t[r] = (cl - yl[r] * rpl[r]) / sl[r] - (cu - yu[r] * rpu[r]) / su[r]
            _rows_t(t, w, At)
            for k in range(F):
                for l in range(b):
                    i = zindex[k, l]
                    rhs[k, l] = -rd[i] + At[i]
            blocks.solve(kdiag, koff, colptr, rows, size, rhs)
            for k in range(F):
                for l in range(b):
                    dx[zindex[k, l]] = rhs[k, l]
            _rows(dx, w, dAx)
            for r in range(m):
                if phase == 0:
                    cl = -sl[r] * yl[r]
                    cu = -su[r] * yu[r]
                else:
                    cl = -sl[r] * yl[r] + sigma * mu - dsl_a[r] * dyl_a[r]
                    cu = -su[r] * yu[r] + sigma * mu - dsu_a[r] * dyu_a[r]
                dsl[r] = dAx[r] + rpl[r]
                dsu[r] = -dAx[r] + rpu[r]
                dyl[r] = (cl - yl[r] * dsl[r]) / sl[r]
                dyu[r] = (cu - yu[r] * dsu[r]) / su[r]
            a_p = min(_max_step(sl, dsl, 1.0), _max_step(su, dsu, 1.0))
            a_d = min(_max_step(yl, dyl, 1.0), _max_step(yu, dyu, 1.0))
            if phase == 0:
                mu_aff = 0.0
                for r in range(m):
                    mu_aff += (sl[r] + a_p * dsl[r]) * (yl[r] + a_d * dyl[r]) + \
                              (su[r] + a_p * dsu[r]) * (yu[r] + a_d * dyu[r])
                mu_aff /= 2 * m
                sigma = (mu_aff / mu) ** 3 if mu > 0 else 0.0
                for r in range(m):
                    dsl_a[r], dsu_a[r], dyl_a[r], dyu_a[r] = dsl[r], dsu[r], dyl[r], dyu[r]
        a_p = min(_max_step(sl, dsl, 0.995), _max_step(su, dsu, 0.995))
        a_d = min(_max_step(yl, dyl, 0.995), _max_step(yu, dyu, 0.995))
        for i in range(n):
            x[i] += a_p * dx[i]
        for r in range(m):
            Ax[r] += a_p * dAx[r]
            sl[r] += a_p * dsl[r]
            su[r] += a_p * dsu[r]
            yl[r] += a_d * dyl[r]
            yu[r] += a_d * dyu[r]
    active = np.zeros(m, np.int8)
    for r in range(m):
        if sl[r] < yl[r]:
            active[r] = -1
        elif su[r] < yu[r]:
            active[r] = 1
    return status, x, active, it


class InteriorPointQP:
    """:func:`solve_qp` with its work arrays for one block layout."""

    def __init__(self, layout: blocks.BlockLayout, width: int):
        self.layout, self.width = layout, width
        F, b = layout.n_followers, layout.block
        self.kdiag = np.empty((F, b, b))
        self.koff = np.empty((layout.n_off, b, b))
        self.iterations = 0

    def solve(self, diag, off, g, lo, hi, dlo, dhi, tol: float = TOL):
        """``(δ, active)``, δ None when the method did not reach ``tol`` or a stall at rounding
        level."""
        lay = self.layout
        status, x, active, its = solve_qp(diag, off, lay.colptr, lay.rows, lay.slot, lay.structural, lay.zindex,
                                          lay.position, g, lo, hi, dlo, dhi, self.width, self.kdiag, self.koff,
                                          tol, MAX_ITERATIONS)
        self.iterations += its
        return (x if status in (1, 2) else None), active


def warm_up() -> None:
    lay = blocks.block_layout(3, ((0, 1), (0, 2), (1, 2)), 1)
    b, F = lay.block, lay.n_followers
    n = F * b
    diag = np.tile(np.eye(b) * 4.0, (F, 1, 1))
    off = np.zeros((lay.n_off, b, b))
    ones = np.ones(n)
    solve_qp(diag, off, lay.colptr, lay.rows, lay.slot, lay.structural, lay.zindex, lay.position, ones, -ones,
             ones, -ones, ones, n, np.empty_like(diag), np.empty_like(off), TOL, MAX_ITERATIONS)
