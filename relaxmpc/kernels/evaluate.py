"""Compiled evaluation of the built-in parts of an MPC problem: the prediction (single integrator or
unicycle), the cost terms as one table of edge residuals plus the input quadratics, the SCP model
(gradient and block Hessian) and the linearized constraint rows.

Every built-in cost term on positions is a sum over (step k, entry e) of ``w_e ||r(x_e(k))||²``
with ``x_e = p_b - p_a`` the vector between two robots (a may be the leader):

* DISTANCE (the distance term, SPEC §3): ``r = t_e - ||x||²`` with ``t_e = d*_e²``;
* BEARING (the bearing term): ``r = x - ||x|| β_e`` (2 residuals, β_e a unit vector);
* OFFSET (the absolute and centroid terms): ``r = x*_e - x``. The absolute term is the entries
  (0, f); the centroid term is every pair with weight q/N, by the identity
  ``Σ_i ||a_i - ā||² = (1/N) Σ_{i<j} ||a_i - a_j||²``.

With ``J_x = ∂r/∂x`` and ``C_x = Σ_i r_i ∇²r_i`` an entry's gradient in x is ``2w J_xᵀr`` and its
Hessian ``2w (J_xᵀJ_x + C_x)``; the model keeps ``J_xᵀJ_x`` (Gauss-Newton), adds the positive
semidefinite part of ``C_x`` (convexified), or adds ``C_x`` with its negative part scaled by
``alpha`` (Newton, ``alpha = 1`` exact). The chain to the inputs goes through the position
sensitivities: for the single integrator ``∂p_f(k)/∂u_f(j) = Te M[k, j] I₂`` (M the hold
matrix), for other models a dense ``2 x b`` block per follower and step.

Data travel in tuples (the program of :mod:`relaxmpc.evaluation.program`):

* ``model = (kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu)``;
* ``costs = (kind, a, b, weight, param, slot, rate_weight, magnitude_weight)`` (E entries);
* ``rows = (kind, a, b, step, param)`` edge rows ``g <= 0`` (MINIMUM_DISTANCE: ``t - ||x||²``);
  ``prows = (indptr, indices, data, upper)`` rows linear in the positions, ``A vec(P) <= upper``;
  ``irows = (indptr, indices, data, upper)`` rows linear in the inputs, ``A z <= upper``;
* ``lay = (zindex, block_of, local_of, position, colptr, rows, slot, structural)``.
"""

from __future__ import annotations

import numpy as np

from .jit import njit

SINGLE_INTEGRATOR, UNICYCLE, GIVEN = 0, 1, 2  # model kinds (GIVEN: positions and sensitivities computed outside)
DISTANCE, BEARING, OFFSET = 0, 1, 2  # edge residual kinds
MINIMUM_DISTANCE = 0  # edge row kinds
GAUSS_NEWTON, CONVEXIFIED, NEWTON = 0, 1, 2
DAMPING = (1.0, 0.5, 0.25)  # the Newton model's negative curvature scaled by these in turn
TINY_LENGTH = 1e-12


# ---------------------------------------------------------------------------- prediction
@njit
def predict(z, model, P, S, sensitivities):
    """Positions ``P (Np, N, 2)`` of every robot at k = 1..Np (row 0 the leader), and for the
    unicycle (with ``sensitivities``) ``S (Np, F, 2, b)``: ``∂p_f(k)/∂(block of f)``."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np, Nc = hold.shape
    F = p0.shape[0]
    width = F * nu
    for k in range(Np):
        P[k, 0, 0] = leader[k, 0]
        P[k, 0, 1] = leader[k, 1]
    if kind == SINGLE_INTEGRATOR:
        for f in range(F):
            for d in range(2):
                acc = p0[f, d]
                for k in range(Np):
                    j = applied[k]
                    acc += Te * (z[j * width + f * nu + d] + drift[f, d])
                    P[k, f + 1, d] = acc
        return
    # unicycle: state (x, y, θ), inputs (v, ω), forward Euler; sensitivities by forward recursion
    b = nu * Nc
    sx = np.zeros(b)
    sy = np.zeros(b)
    sth = np.zeros(b)
    for f in range(F):
        x, y, th = p0[f, 0], p0[f, 1], theta0[f]
        if sensitivities:
            sx[:] = 0.0
            sy[:] = 0.0
            sth[:] = 0.0
        for k in range(Np):
            j = applied[k]
            v = z[j * width + f * nu]
            w = z[j * width + f * nu + 1]
            c, s = np.cos(th), np.sin(th)
            if sensitivities:
                for l in range(b):
                    t = sth[l]
                    sx[l] += -Te * v * s * t
                    sy[l] += Te * v * c * t
                sx[j * nu] += Te * c
                sy[j * nu] += Te * s
                sth[j * nu + 1] += Te
                for l in range(b):
                    S[k, f, 0, l] = sx[l]
                    S[k, f, 1, l] = sy[l]
            x += Te * v * c + Te * drift[f, 0]
            y += Te * v * s + Te * drift[f, 1]
            th += Te * w
            P[k, f + 1, 0] = x
            P[k, f + 1, 1] = y


@njit
def headings(z, model, out):
    """The unicycle's predicted headings ``(Np, F)`` (for the log and the user parts)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np = hold.shape[0]
    F = p0.shape[0]
    width = F * nu
    for f in range(F):
        th = theta0[f]
        for k in range(Np):
            th += Te * z[applied[k] * width + f * nu + 1]
            out[k, f] = th


# ---------------------------------------------------------------------------- one edge entry
@njit
def entry(kind, x0, x1, p0, p1, weight, curvature, alpha, need):
    """``(value, γ0, γ1, Γ00, Γ01, Γ11)``: the entry's value ``w ||r||²``, its gradient in x and
    (``need``) its model Hessian in x (see the module docstring)."""
    if kind == DISTANCE:
        r = p0 - x0 * x0 - x1 * x1
        value = weight * r * r
        if not need:
            return value, 0.0, 0.0, 0.0, 0.0, 0.0
        g0, g1 = -4.0 * weight * r * x0, -4.0 * weight * r * x1
        h00, h01, h11 = 8.0 * weight * x0 * x0, 8.0 * weight * x0 * x1, 8.0 * weight * x1 * x1
        c = 0.0  # C_x = -2 r I: positive semidefinite part where r < 0 (the edge is too long)
        if curvature == CONVEXIFIED:
            c = min(r, 0.0)
        elif curvature == NEWTON:
            c = r if r < 0.0 else alpha * r
        h00 -= 4.0 * weight * c
        h11 -= 4.0 * weight * c
        return value, g0, g1, h00, h01, h11
    if kind == BEARING:
        length = np.sqrt(x0 * x0 + x1 * x1)
        r0, r1 = x0 - length * p0, x1 - length * p1
        value = weight * (r0 * r0 + r1 * r1)
        if not need:
            return value, 0.0, 0.0, 0.0, 0.0, 0.0
        ls = max(length, TINY_LENGTH)
        u0, u1 = x0 / ls, x1 / ls
        # J = I - β ûᵀ
        j00, j01, j10, j11 = 1.0 - p0 * u0, -p0 * u1, -p1 * u0, 1.0 - p1 * u1
        g0 = 2.0 * weight * (j00 * r0 + j10 * r1)
        g1 = 2.0 * weight * (j01 * r0 + j11 * r1)
        h00 = 2.0 * weight * (j00 * j00 + j10 * j10)
        h01 = 2.0 * weight * (j00 * j01 + j10 * j11)
        h11 = 2.0 * weight * (j01 * j01 + j11 * j11)
        if curvature != GAUSS_NEWTON:  # C_x = -(r·β)(I - ûûᵀ)/|x|, positive semidefinite
            c = -(r0 * p0 + r1 * p1) / ls
            h00 += 2.0 * weight * c * (1.0 - u0 * u0)
            h01 -= 2.0 * weight * c * u0 * u1
            h11 += 2.0 * weight * c * (1.0 - u1 * u1)
        return value, g0, g1, h00, h01, h11
    # OFFSET: r = x* - x
    r0, r1 = p0 - x0, p1 - x1
    value = weight * (r0 * r0 + r1 * r1)
    return value, -2.0 * weight * r0, -2.0 * weight * r1, 2.0 * weight, 0.0, 2.0 * weight


# ---------------------------------------------------------------------------- objective
@njit
def cost_value(z, P, model, costs):
    """J of the compiled cost parts at z (positions P from :func:`predict`)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    ekind, ea, eb, ew, epar, eslot, w_rate, w_mag = costs
    Np = hold.shape[0]
    total = 0.0
    for e in range(ekind.size):
        a, b_, k_ = ea[e], eb[e], ekind[e]
        for k in range(Np):
            x0 = P[k, b_, 0] - P[k, a, 0]
            x1 = P[k, b_, 1] - P[k, a, 1]
            value, _, _, _, _, _ = entry(k_, x0, x1, epar[e, 0], epar[e, 1], ew[e], np.int64(0), 1.0, np.bool_(False))
            total += value
    if w_rate != 0.0 or w_mag != 0.0:
        width = previous.size
        rate = 0.0
        mag = 0.0
        for i in range(z.size):
            before = previous[i] if i < width else z[i - width]
            d = z[i] - before
            rate += d * d
            mag += z[i] * z[i]
        total += w_rate * rate + w_mag * mag
    return total


# ---------------------------------------------------------------------------- the model
@njit
def _add_input_terms(z, w_rate, w_mag, previous, block_of, local_of, diag, g):
    n = z.size
    width = previous.size
    for i in range(n):
        k, a = block_of[i], local_of[i]
        if w_rate != 0.0:
            inc = z[i] - (previous[i] if i < width else z[i - width])
            if i + width < n:
                nxt = z[i + width] - z[i]
                g[i] += 2.0 * w_rate * (inc - nxt)
                diag[k, a, a] += 4.0 * w_rate
                a2 = local_of[i + width]
                diag[k, a, a2] -= 2.0 * w_rate
                diag[k, a2, a] -= 2.0 * w_rate
            else:
                g[i] += 2.0 * w_rate * inc
                diag[k, a, a] += 2.0 * w_rate
        if w_mag != 0.0:
            g[i] += 2.0 * w_mag * z[i]
            diag[k, a, a] += 2.0 * w_mag


@njit
def _scatter_entry(a, b_, slot_e, gam, Gam, S, model, position, zindex, diag, off, g, W, C):
    """Add one edge entry's derivatives in x (``gam (Np, 2)``, ``Gam (Np, 2, 2)``) to g and the
    blocks through the position sensitivities (``W``, ``C`` work arrays for the single
    integrator)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np, Nc = hold.shape
    F = p0.shape[0]
    width = F * nu
    if kind == SINGLE_INTEGRATOR:
        W[:] = 0.0
        C[:] = 0.0
        for k in range(Np):
            for j in range(Nc):
                hj = hold[k, j]
                if hj == 0.0:
                    continue
                W[j, 0] += hj * gam[k, 0]
                W[j, 1] += hj * gam[k, 1]
                for l in range(Nc):
                    w = hj * hold[k, l]
                    if w != 0.0:
                        C[j, l, 0] += w * Gam[k, 0, 0]
                        C[j, l, 1] += w * Gam[k, 0, 1]
                        C[j, l, 2] += w * Gam[k, 1, 1]
        t2 = Te * Te
        for end in range(2):
            robot = b_ if end == 0 else a
            if robot == 0:
                continue
            f = robot - 1
            sign = 1.0 if end == 0 else -1.0
            D = diag[position[f]]
            for j in range(Nc):
                g[j * width + f * nu] += sign * Te * W[j, 0]
                g[j * width + f * nu + 1] += sign * Te * W[j, 1]
                for l in range(Nc):
                    D[j * nu, l * nu] += t2 * C[j, l, 0]
                    D[j * nu, l * nu + 1] += t2 * C[j, l, 1]
                    D[j * nu + 1, l * nu] += t2 * C[j, l, 1]
                    D[j * nu + 1, l * nu + 1] += t2 * C[j, l, 2]
        if slot_e >= 0:  # -Te² C; C is symmetric in (j, l) and in its 2 x 2 part: either end's rows
            B = off[slot_e]
            for j in range(Nc):
                for l in range(Nc):
                    B[j * nu, l * nu] -= t2 * C[j, l, 0]
                    B[j * nu, l * nu + 1] -= t2 * C[j, l, 1]
                    B[j * nu + 1, l * nu] -= t2 * C[j, l, 1]
                    B[j * nu + 1, l * nu + 1] -= t2 * C[j, l, 2]
        return
    b = S.shape[3]
    Ga = np.empty((2, b))
    Gb = np.empty((2, b))
    fa, fb = a - 1, b_ - 1
    for k in range(Np):
        h00, h01, h11 = Gam[k, 0, 0], Gam[k, 0, 1], Gam[k, 1, 1]
        for end in range(2):
            f = fb if end == 0 else fa
            if f < 0:
                continue
            sign = 1.0 if end == 0 else -1.0
            kk = position[f]
            G = Gb if end == 0 else Ga
            for l in range(b):
                s0, s1 = S[k, f, 0, l], S[k, f, 1, l]
                G[0, l] = h00 * s0 + h01 * s1
                G[1, l] = h01 * s0 + h11 * s1
                g[zindex[kk, l]] += sign * (gam[k, 0] * s0 + gam[k, 1] * s1)
            D = diag[kk]
            for r in range(b):
                s0, s1 = S[k, f, 0, r], S[k, f, 1, r]
                for c in range(b):
                    D[r, c] += s0 * G[0, c] + s1 * G[1, c]
        if slot_e >= 0:
            # block (i, k) of the later-eliminated follower i: -S_iᵀ Γ S_k
            if position[fa] > position[fb]:
                fi, Gk = fa, Gb
            else:
                fi, Gk = fb, Ga
            B = off[slot_e]
            for r in range(b):
                s0, s1 = S[k, fi, 0, r], S[k, fi, 1, r]
                for c in range(b):
                    B[r, c] -= s0 * Gk[0, c] + s1 * Gk[1, c]


@njit
def model_blocks(z, P, S, model, costs, lay, curvature, alpha, diag, off, g):
    """Gradient g (z order) and the model Hessian of the compiled cost parts, *added* to the block
    storage ``diag``, ``off`` (:mod:`relaxmpc.evaluation.layout`) and to g; ``S`` the position
    sensitivities for models other than the single integrator."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    ekind, ea, eb, ew, epar, eslot, w_rate, w_mag = costs
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    Np, Nc = hold.shape
    _add_input_terms(z, w_rate, w_mag, previous, block_of, local_of, diag, g)
    gam = np.empty((Np, 2))
    Gam = np.empty((Np, 2, 2))
    W = np.empty((Nc, 2))
    C = np.empty((Nc, Nc, 3))
    curved = kind == UNICYCLE and curvature == NEWTON  # the prediction's own curvature joins the model
    Gp = np.zeros((Np, p0.shape[0], 2) if curved else (1, 1, 2))  # ∂J/∂p_f(k)
    for e in range(ekind.size):
        a, b_ = ea[e], eb[e]
        for k in range(Np):
            x0 = P[k, b_, 0] - P[k, a, 0]
            x1 = P[k, b_, 1] - P[k, a, 1]
            _, g0, g1, h00, h01, h11 = entry(ekind[e], x0, x1, epar[e, 0], epar[e, 1], ew[e], curvature, alpha,
                                             np.bool_(True))
            gam[k, 0], gam[k, 1] = g0, g1
            Gam[k, 0, 0], Gam[k, 0, 1], Gam[k, 1, 0], Gam[k, 1, 1] = h00, h01, h01, h11
            if curved:
                if b_ > 0:
                    Gp[k, b_ - 1, 0] += g0
                    Gp[k, b_ - 1, 1] += g1
                if a > 0:
                    Gp[k, a - 1, 0] -= g0
                    Gp[k, a - 1, 1] -= g1
        _scatter_entry(a, b_, eslot[e], gam, Gam, S, model, position, zindex, diag, off, g, W, C)
    if curved:
        _unicycle_curvature(z, model, Gp, alpha, block_of, local_of, diag)


@njit
def _unicycle_curvature(z, model, Gp, alpha, block_of, local_of, diag):
    """Add ``alpha Σ_k γ_f(k)ᵀ ∂²p_f(k)/∂u_f²`` to each follower's diagonal block: the unicycle
    prediction's second derivatives (``Gp (Np, F, 2)`` the compiled parts' ``γ_f(k) = ∂J/∂p_f(k)``).
    With ``p_x(k) = x0 + Te Σ_{i<=k} v_j(i) cos θ_i`` and ``θ_i = θ0 + Te Σ_{m<i} ω_j(m)``, the
    sums over k become suffix sums of γ: ``∂²/∂v_a∂ω_c`` gathers ``Te² n_i(c) (-Γx sin θ_i + Γy
    cos θ_i)`` over the steps i applying input a, ``∂²/∂ω_c∂ω_d`` gathers ``Te³ v n_i(c) n_i(d)
    (-Γx cos θ_i - Γy sin θ_i)``, ``n_i(c)`` the earlier steps applying input c."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np, Nc = hold.shape
    F = p0.shape[0]
    width = F * nu
    count = np.zeros(Nc)
    suffix = np.empty((Np, 2))
    for f in range(F):
        gx = gy = 0.0
        for i in range(Np - 1, -1, -1):
            gx += Gp[i, f, 0]
            gy += Gp[i, f, 1]
            suffix[i, 0], suffix[i, 1] = gx, gy
        th = theta0[f]
        count[:] = 0.0
        base = f * nu
        for i in range(Np):
            j = applied[i]
            iv = j * width + base
            v = z[iv]
            c, s = np.cos(th), np.sin(th)
            A = alpha * Te * Te * (-suffix[i, 0] * s + suffix[i, 1] * c)
            B = alpha * Te * Te * Te * v * (-suffix[i, 0] * c - suffix[i, 1] * s)
            kb, lv = block_of[iv], local_of[iv]
            for cc in range(Nc):
                if count[cc] == 0.0:
                    continue
                lw = local_of[cc * width + base + 1]
                diag[kb, lv, lw] += A * count[cc]
                diag[kb, lw, lv] += A * count[cc]
                for d in range(Nc):
                    if count[d] != 0.0:
                        diag[kb, lw, local_of[d * width + base + 1]] += B * count[cc] * count[d]
            th += Te * z[iv + 1]
            count[j] += 1.0


@njit
def edge_vectors(P, ea, eb, out):
    """``out[k, e] = p_b(k) - p_a(k)`` for pairs (ea, eb)."""
    for k in range(P.shape[0]):
        for e in range(ea.size):
            out[k, e, 0] = P[k, eb[e], 0] - P[k, ea[e], 0]
            out[k, e, 1] = P[k, eb[e], 1] - P[k, ea[e], 1]


@njit
def add_pair_residuals(z, P, S, model, ea, eb, eslot, res, jac, curv, weight, lay, diag, off, g):
    """Add a least-squares term given on pair vectors (``res (Np, m, p)``, ``jac (Np, m, p, 2)``
    and ``curv (Np, m, 2, 2)``, its curvature ``C_x = Σ_q r_q ∇²r_q``; a user
    :class:`~relaxmpc.PairTerm`) to g and the blocks: Gauss-Newton in x plus the positive
    semidefinite part of ``C_x`` (curv of shape ``(0, 0, 2, 2)``: Gauss-Newton only)."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    Np, Nc = model[2].shape
    W = np.empty((Nc, 2))
    C = np.empty((Nc, Nc, 3))
    gam = np.empty((Np, 2))
    Gam = np.empty((Np, 2, 2))
    p = res.shape[2]
    curved = curv.shape[0] > 0
    for e in range(ea.size):
        for k in range(Np):
            g0 = g1 = h00 = h01 = h11 = 0.0
            for q in range(p):
                j0, j1, r = jac[k, e, q, 0], jac[k, e, q, 1], res[k, e, q]
                g0 += j0 * r
                g1 += j1 * r
                h00 += j0 * j0
                h01 += j0 * j1
                h11 += j1 * j1
            if curved:
                c00, c01, c11 = psd_part(curv[k, e, 0, 0], 0.5 * (curv[k, e, 0, 1] + curv[k, e, 1, 0]),
                                         curv[k, e, 1, 1])
                h00 += c00
                h01 += c01
                h11 += c11
            gam[k, 0], gam[k, 1] = 2.0 * weight * g0, 2.0 * weight * g1
            Gam[k, 0, 0], Gam[k, 0, 1] = 2.0 * weight * h00, 2.0 * weight * h01
            Gam[k, 1, 0], Gam[k, 1, 1] = 2.0 * weight * h01, 2.0 * weight * h11
        _scatter_entry(ea[e], eb[e], eslot[e], gam, Gam, S, model, position, zindex, diag, off, g, W, C)


@njit
def position_gram(indptr, indices, data, n_robots, pair_of, scale, GamD, GamP):
    """Add ``scale * JᵀJ`` of a position Jacobian (CSR; column ``(k N + i) 2 + d``) to per-step
    blocks: ``GamD[k, i]`` robot i's own 2 × 2 block, ``GamP[k, e]`` the block ``B[d_i, d_j]``
    of the follower pair ``e = pair_of[i, j]`` (i < j). The leader's columns are left out (its
    motion is data). False, with the blocks partly added, when a row spans two steps or
    couples a pair ``pair_of`` does not hold."""
    width = 2 * n_robots
    for row in range(indptr.size - 1):
        for p in range(indptr[row], indptr[row + 1]):
            c1 = indices[p]
            i = (c1 // 2) % n_robots
            if i == 0:
                continue
            k = c1 // width
            d1 = c1 % 2
            v1 = scale * data[p]
            for q in range(indptr[row], indptr[row + 1]):
                c2 = indices[q]
                j = (c2 // 2) % n_robots
                if j == 0:
                    continue
                if c2 // width != k:
                    return False
                if i == j:
                    GamD[k, i, d1, c2 % 2] += v1 * data[q]
                elif i < j:
                    e = pair_of[i, j]
                    if e < 0:
                        return False
                    GamP[k, e, d1, c2 % 2] += v1 * data[q]
    return True


@njit
def _scatter_cross(fi, fj, slot_e, B, S, model, position, off, C4):
    """Add ``Σ_k S_i(k)ᵀ B(k) S_j(k)`` (followers fi and fj, ``B (Np, 2, 2)`` with fi's position
    coordinates as rows) to their off block, stored with the later-eliminated follower's rows
    (``C4 (Nc, Nc, 2, 2)`` work array for the single integrator)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np, Nc = hold.shape
    swap = position[fi] < position[fj]
    Blk = off[slot_e]
    if kind == SINGLE_INTEGRATOR:
        C4[:] = 0.0
        for k in range(Np):
            for j in range(Nc):
                hj = hold[k, j]
                if hj == 0.0:
                    continue
                for l in range(Nc):
                    w = hj * hold[k, l]
                    if w != 0.0:
                        for d1 in range(2):
                            for d2 in range(2):
                                C4[j, l, d1, d2] += w * B[k, d1, d2]
        t2 = Te * Te
        for j in range(Nc):
            for l in range(Nc):
                for d1 in range(2):
                    for d2 in range(2):
                        if swap:
                            Blk[l * nu + d2, j * nu + d1] += t2 * C4[j, l, d1, d2]
                        else:
                            Blk[j * nu + d1, l * nu + d2] += t2 * C4[j, l, d1, d2]
        return
    b = S.shape[3]
    for k in range(Np):
        for r in range(b):
            for c in range(b):
                v = 0.0
                for d1 in range(2):
                    for d2 in range(2):
                        v += S[k, fi, d1, r] * B[k, d1, d2] * S[k, fj, d2, c]
                if swap:
                    Blk[c, r] += v
                else:
                    Blk[r, c] += v


@njit
def add_position_blocks(z, P, S, model, gP, GamD, fa, fb, pslot, GamP, lay, diag, off, g):
    """Add a term given in the positions by per-step blocks to g and the model blocks: the
    gradient ``gP (Np, N, 2)`` and each follower's own block ``GamD (Np, N, 2, 2)`` as entries
    on the edges from the leader (the built-in terms' scatter), the cross block ``GamP[:, e]``
    of each coupled pair of followers (fa[e], fb[e]) (0-based) into their off block."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    Np, Nc = model[2].shape
    W = np.empty((Nc, 2))
    C = np.empty((Nc, Nc, 3))
    C4 = np.empty((Nc, Nc, 2, 2))
    gam = np.empty((Np, 2))
    Gam = np.empty((Np, 2, 2))
    for i in range(1, gP.shape[1]):
        gam[:] = gP[:, i]
        for k in range(Np):
            Gam[k, 0, 0] = GamD[k, i, 0, 0]
            Gam[k, 0, 1] = Gam[k, 1, 0] = 0.5 * (GamD[k, i, 0, 1] + GamD[k, i, 1, 0])
            Gam[k, 1, 1] = GamD[k, i, 1, 1]
        _scatter_entry(0, i, -1, gam, Gam, S, model, position, zindex, diag, off, g, W, C)
    for e in range(fa.size):
        _scatter_cross(fa[e], fb[e], pslot[e], GamP[:, e], S, model, position, off, C4)


@njit
def psd_rows(C, size, F):
    """Per block q (``C[q]`` its first ``size[q]`` rows and columns, made symmetric): the rows
    ``F[q] = Λ₊^½ Qᵀ`` of its positive semidefinite part ``Q Λ₊ Qᵀ = F[q]ᵀF[q]`` (zero past the
    size; 2 × 2 blocks in closed form). False where an entry is not finite."""
    nb = C.shape[0]
    F[:] = 0.0
    for q in range(nb):
        s = size[q]
        for a in range(s):
            for b in range(s):
                if not np.isfinite(C[q, a, b]):
                    return False
        if s == 1:
            F[q, 0, 0] = np.sqrt(max(C[q, 0, 0], 0.0))
        elif s == 2:
            a, d = C[q, 0, 0], C[q, 1, 1]
            b = 0.5 * (C[q, 0, 1] + C[q, 1, 0])
            mid, rad = 0.5 * (a + d), np.sqrt(0.25 * (a - d) ** 2 + b * b)
            for j in range(2):
                lam = mid + rad if j == 0 else mid - rad
                if lam <= 0.0:
                    continue
                if b == 0.0:
                    v0, v1 = (1.0, 0.0) if (a >= d) == (j == 0) else (0.0, 1.0)
                else:
                    x0, x1 = b, lam - a
                    y0, y1 = lam - d, b
                    if x0 * x0 + x1 * x1 >= y0 * y0 + y1 * y1:
                        v0, v1 = x0, x1
                    else:
                        v0, v1 = y0, y1
                    n = np.sqrt(v0 * v0 + v1 * v1)
                    v0, v1 = v0 / n, v1 / n
                r = np.sqrt(lam)
                F[q, j, 0], F[q, j, 1] = r * v0, r * v1
        elif s > 2:
            A = np.empty((s, s))
            for a in range(s):
                for b in range(s):
                    A[a, b] = 0.5 * (C[q, a, b] + C[q, b, a])
            lam, Q = np.linalg.eigh(A)
            for j in range(s):
                if lam[j] > 0.0:
                    r = np.sqrt(lam[j])
                    for a in range(s):
                        F[q, j, a] = r * Q[a, j]
    return True


@njit
def difference_curvature(res, jac, jac_d, h, d, out):
    """Column d of ``C_x = Σ_q r_q ∇²r_q`` per pair and step by forward differences:
    ``out[k, e, :, d] = Σ_q r_q (jac_d - jac)[k, e, q, :] / h[k, e, d]`` (jac_d the Jacobian at
    the pair vectors moved by ``h e_d``)."""
    Np, m, p = res.shape
    for k in range(Np):
        for e in range(m):
            c0 = c1 = 0.0
            for q in range(p):
                c0 += res[k, e, q] * (jac_d[k, e, q, 0] - jac[k, e, q, 0])
                c1 += res[k, e, q] * (jac_d[k, e, q, 1] - jac[k, e, q, 1])
            out[k, e, 0, d] = c0 / h[k, e, d]
            out[k, e, 1, d] = c1 / h[k, e, d]


@njit
def psd_part(a, b, c):
    """The positive semidefinite part ``(a', b', c')`` of the symmetric 2 x 2 matrix
    ``[[a, b], [b, c]]`` (its negative eigenvalues set to zero)."""
    mean = 0.5 * (a + c)
    radius = np.sqrt(0.25 * (a - c) * (a - c) + b * b)
    low, high = mean - radius, mean + radius
    if low >= 0.0:
        return a, b, c
    if high <= 0.0:
        return 0.0, 0.0, 0.0
    # one positive eigenvalue: high v vᵀ, v its eigenvector ((b, high - a) or (high - c, b),
    # whichever is the longer: one of them is zero when b = 0)
    v0, v1 = b, high - a
    n2 = v0 * v0 + v1 * v1
    w0, w1 = high - c, b
    if w0 * w0 + w1 * w1 > n2:
        v0, v1, n2 = w0, w1, w0 * w0 + w1 * w1
    return high * v0 * v0 / n2, high * v0 * v1 / n2, high * v1 * v1 / n2


# ---------------------------------------------------------------------------- constraint rows
@njit
def row_violation(z, P, model, rows, prows, irows):
    """``(Σ max(g, 0), max g⁺)`` over every compiled constraint row at z."""
    ekind, ea, eb, ek, epar = rows
    total, worst = 0.0, 0.0
    for r in range(ekind.size):
        k, a, b_ = ek[r], ea[r], eb[r]
        x0 = P[k, b_, 0] - P[k, a, 0]
        x1 = P[k, b_, 1] - P[k, a, 1]
        v = epar[r, 0] - x0 * x0 - x1 * x1
        if v > 0.0:
            total += v
            worst = max(worst, v)
    for part in range(2):
        indptr, indices, data, upper = prows if part == 0 else irows
        for r in range(upper.size):
            v = -upper[r]
            for t in range(indptr[r], indptr[r + 1]):
                c = indices[t]
                if part == 0:
                    v += data[t] * P[c // (2 * P.shape[1]), (c // 2) % P.shape[1], c % 2]
                else:
                    v += data[t] * z[c]
            if v > 0.0:
                total += v
                worst = max(worst, v)
    return total, worst


@njit
def _chain_row(k, f, sign, c0, c1, S, model, out_idx, out_val, nnz):
    """Append ``sign (c0, c1) · ∂p_f(k)/∂z`` to a row (single integrator: its hold structure)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Nc = hold.shape[1]
    width = p0.shape[0] * nu
    if kind == SINGLE_INTEGRATOR:
        for j in range(Nc):
            h = hold[k, j]
            if h == 0.0:
                continue
            out_idx[nnz] = j * width + f * nu
            out_val[nnz] = sign * Te * h * c0
            out_idx[nnz + 1] = j * width + f * nu + 1
            out_val[nnz + 1] = sign * Te * h * c1
            nnz += 2
        return nnz
    b = S.shape[3]
    for l in range(b):
        v = sign * (c0 * S[k, f, 0, l] + c1 * S[k, f, 1, l])
        if v != 0.0:
            j, c = l // nu, l % nu
            out_idx[nnz] = j * width + f * nu + c
            out_val[nnz] = v
            nnz += 1
    return nnz


@njit
def linearize_rows(z, P, S, model, rows, prows, irows, lo, hi, screen, indptr, indices, data, values, origin,
                   row_width, select):
    """The constraint rows linearized at z, ``values + C δ <= 0``, as CSR (preallocated; returns
    the row count): the rows marked in ``select`` (by index among all rows; size 0: all). A row
    whose largest value over the step box ``lo <= δ <= hi`` is below ``-screen`` cannot be
    active in the step QP and is left out (``screen < 0``: keep all). ``origin[r]`` is the row's
    index among all rows (for the multipliers); ``row_width`` bounds the nonzeros of one row."""
    every = select.size == 0
    ekind, ea, eb, ek, epar = rows
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    N = P.shape[1]
    F = p0.shape[0]
    count = 0
    nnz = 0
    tmp_i = np.empty(row_width, np.int64)
    tmp_v = np.empty(row_width)
    total = 0
    # single integrator: |Δx_e(k)| <= Te Σ_j M[k, j] (reach_a + reach_b) per component, with each
    # follower's largest step; a row whose linearization cannot reach -screen is skipped unbuilt
    reach = np.zeros(F + 1)
    steps_sum = np.zeros(hold.shape[0])
    if kind == SINGLE_INTEGRATOR and screen >= 0.0:
        width = F * nu
        for i in range(lo.size):
            f = (i % width) // nu
            reach[f + 1] = max(reach[f + 1], abs(lo[i]), abs(hi[i]))
        for k in range(hold.shape[0]):
            for j in range(hold.shape[1]):
                steps_sum[k] += hold[k, j]
    for r in range(ekind.size):
        if not every and not select[total]:
            total += 1
            continue
        k, a, b_ = ek[r], ea[r], eb[r]
        x0 = P[k, b_, 0] - P[k, a, 0]
        x1 = P[k, b_, 1] - P[k, a, 1]
        v = epar[r, 0] - x0 * x0 - x1 * x1
        if kind == SINGLE_INTEGRATOR and screen >= 0.0 and \
                v + 2.0 * (abs(x0) + abs(x1)) * Te * steps_sum[k] * (reach[a] + reach[b_]) < -screen:
            total += 1
            continue
        m = 0
        if b_ > 0:
            m = _chain_row(k, b_ - 1, 1.0, -2.0 * x0, -2.0 * x1, S, model, tmp_i, tmp_v, m)
        if a > 0:
            m = _chain_row(k, a - 1, -1.0, -2.0 * x0, -2.0 * x1, S, model, tmp_i, tmp_v, m)
        count, nnz = _keep(v, tmp_i, tmp_v, m, lo, hi, screen, count, nnz, indptr, indices, data, values, origin,
                           total)
        total += 1
    for part in range(2):
        pind, pidx, pdat, upper = prows if part == 0 else irows
        for r in range(upper.size):
            if not every and not select[total]:
                total += 1
                continue
            v = -upper[r]
            m = 0
            for t in range(pind[r], pind[r + 1]):
                c = pidx[t]
                if part == 0:
                    k, i, d = c // (2 * N), (c // 2) % N, c % 2
                    v += pdat[t] * P[k, i, d]
                    if i > 0:
                        m = _chain_row(k, i - 1, 1.0, pdat[t] if d == 0 else 0.0, pdat[t] if d == 1 else 0.0, S,
                                       model, tmp_i, tmp_v, m)
                else:
                    v += pdat[t] * z[c]
                    tmp_i[m] = c
                    tmp_v[m] = pdat[t]
                    m += 1
            count, nnz = _keep(v, tmp_i, tmp_v, m, lo, hi, screen, count, nnz, indptr, indices, data, values,
                               origin, total)
            total += 1
    return count


@njit
def _keep(v, tmp_i, tmp_v, m, lo, hi, screen, count, nnz, indptr, indices, data, values, origin, total):
    """Append one linearized row (merging duplicate columns) unless it is screened out."""
    if screen >= 0.0:
        top = v
        for t in range(m):
            c, a = tmp_i[t], tmp_v[t]
            top += a * hi[c] if a > 0.0 else a * lo[c]
        if top < -screen:
            return count, nnz
    start = nnz
    for t in range(m):
        c = tmp_i[t]
        found = False
        for q in range(start, nnz):
            if indices[q] == c:
                data[q] += tmp_v[t]
                found = True
                break
        if not found:
            indices[nnz] = c
            data[nnz] = tmp_v[t]
            nnz += 1
    values[count] = v
    origin[count] = total
    indptr[count + 1] = nnz
    return count + 1, nnz


@njit
def row_values(z, P, model, rows, prows, irows, out):
    """The value ``g(z)`` of every compiled row (in row order: edge rows, position rows, input
    rows) into ``out``."""
    ekind, ea, eb, ek, epar = rows
    N = P.shape[1]
    total = 0
    for r in range(ekind.size):
        k, a, b_ = ek[r], ea[r], eb[r]
        x0 = P[k, b_, 0] - P[k, a, 0]
        x1 = P[k, b_, 1] - P[k, a, 1]
        out[total] = epar[r, 0] - x0 * x0 - x1 * x1
        total += 1
    for part in range(2):
        pind, pidx, pdat, upper = prows if part == 0 else irows
        for r in range(upper.size):
            v = -upper[r]
            for t in range(pind[r], pind[r + 1]):
                c = pidx[t]
                if part == 0:
                    v += pdat[t] * P[c // (2 * N), (c // 2) % N, c % 2]
                else:
                    v += pdat[t] * z[c]
            out[total] = v
            total += 1


@njit
def displacement(delta, model, S, dP):
    """The predicted positions' first-order change ``dP (Np, N, 2)`` for an input step δ (the
    leader's rows zero)."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    Np, Nc = hold.shape
    F = p0.shape[0]
    width = F * nu
    dP[:] = 0.0
    if kind == SINGLE_INTEGRATOR:
        for f in range(F):
            for d in range(2):
                acc = 0.0
                for k in range(Np):
                    acc += Te * delta[applied[k] * width + f * nu + d]
                    dP[k, f + 1, d] = acc
        return
    b = S.shape[3]
    for k in range(Np):
        for f in range(F):
            for d in range(2):
                acc = 0.0
                for l in range(b):
                    acc += S[k, f, d, l] * delta[(l // nu) * width + f * nu + (l % nu)]
                dP[k, f + 1, d] = acc


@njit
def linearized_values(delta, dP, P, model, rows, prows, irows, gz, out):
    """Every compiled row's linearization at z evaluated at the step δ, ``g(z) + ∇g(z)ᵀδ``, from
    the displacement ``dP`` of :func:`displacement` (no row is built)."""
    ekind, ea, eb, ek, epar = rows
    N = P.shape[1]
    total = 0
    for r in range(ekind.size):
        k, a, b_ = ek[r], ea[r], eb[r]
        x0 = P[k, b_, 0] - P[k, a, 0]
        x1 = P[k, b_, 1] - P[k, a, 1]
        d0 = dP[k, b_, 0] - dP[k, a, 0]
        d1 = dP[k, b_, 1] - dP[k, a, 1]
        out[total] = gz[total] - 2.0 * (x0 * d0 + x1 * d1)
        total += 1
    for part in range(2):
        pind, pidx, pdat, upper = prows if part == 0 else irows
        for r in range(upper.size):
            v = gz[total]
            for t in range(pind[r], pind[r + 1]):
                c = pidx[t]
                if part == 0:
                    v += pdat[t] * dP[c // (2 * N), (c // 2) % N, c % 2]
                else:
                    v += pdat[t] * delta[c]
            out[total] = v
            total += 1


# ---------------------------------------------------------------------------- limits
@njit
def limits_violation(z, previous, lb, ub, rate):
    """Largest violation of ``lb <= z <= ub`` and ``|Δu| <= rate`` (0 when feasible)."""
    width = previous.size
    worst = 0.0
    for i in range(z.size):
        worst = max(worst, z[i] - ub[i], lb[i] - z[i])
        before = previous[i] if i < width else z[i - width]
        worst = max(worst, abs(z[i] - before) - rate[i])
    return worst


@njit
def stiffen(z, previous, lb, ub, rate, tol, weight, block_of, local_of, diag):
    """Add ``weight a aᵀ`` to H for every input-limit row tight at z (normal a: a unit vector for
    a bound, a row of D for a rate limit); returns how many. While they stay active the step has
    ``aᵀδ = 0``, so the QP's solution is unchanged; the added curvature only makes the model
    convex along directions the limits block."""
    width = previous.size
    count = 0
    for i in range(z.size):
        k, a = block_of[i], local_of[i]
        if z[i] >= ub[i] - tol or z[i] <= lb[i] + tol:
            diag[k, a, a] += weight
            count += 1
        before = previous[i] if i < width else z[i - width]
        if abs(z[i] - before) >= rate[i] - tol:
            diag[k, a, a] += weight
            if i >= width:
                a2 = local_of[i - width]
                diag[k, a2, a2] += weight
                diag[k, a, a2] -= weight
                diag[k, a2, a] -= weight
            count += 1
    return count


@njit
def step_bounds(z, previous, lb, ub, rate, radius, lo, hi, dlo, dhi):
    """Bounds of the step QP: δ within the input limits and the trust region ``|δ| <= radius``,
    Dδ within the rate limits about the current increments."""
    width = previous.size
    for i in range(z.size):
        hi[i] = min(ub[i] - z[i], radius)
        lo[i] = max(lb[i] - z[i], -radius)
        inc = z[i] - (previous[i] if i < width else z[i - width])
        dhi[i] = rate[i] - inc
        dlo[i] = -rate[i] - inc
