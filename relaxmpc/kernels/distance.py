"""Compiled (Numba) evaluation of the distance MPC's objective, gradient and Hessian, edge by edge.

The distance problem's structure (SPEC §3) makes every quantity a sum over (step k, edge e):
edge e = (a, b) sees the follower inputs only through ``v_e(j) = u_b(j) - u_a(j)`` (a leader
endpoint contributes nothing), and its relative position after k steps is

    x_e(k) = x0_e(k) + Te Σ_j M[k, j] v_e(j),          M the (Np x Nc) input-hold matrix,

so the residual ``r_ke = yd_e - ||x_e(k)||²`` and its derivatives cost O(Np Nc² m) per
evaluation: linear in the number of edges, with no Jacobian formed. With
``G_ke = Te (M_k ⊗ s_e ⊗ I2)`` (s_e the edge's row of the incidence matrix, followers only):

    ∇J   = -4 q Σ r_ke G_keᵀ x_e(k) + 2 r Dᵀ(D z - d0)
    ∇²J  =  q Σ (8 G_keᵀ x xᵀ G_ke - 4 c_ke G_keᵀ G_ke) + 2 r DᵀD

where ``c_ke = 0`` is the Gauss-Newton model (linearized squared distances), ``c_ke = min(r_ke, 0)``
keeps the positive semidefinite curvature of the edges that are too long (convexified), and
``c_ke = r_ke`` is the exact Hessian (Newton).

Hessian entries go through ``lookup[row, col]``, the slot of the entry in the output array (-1:
not stored), so one kernel fills a dense matrix (slots = row-major positions) or the data array of a
fixed sparse pattern (e.g. the upper triangle in CSC order).
"""

from __future__ import annotations

import numpy as np

try:
    from numba import njit
except ImportError:  # pragma: no cover - numba is a dependency; plain Python is correct, only slow
    def njit(*args, **kwargs):
        if args and callable(args[0]):
            return args[0]
        return lambda f: f

GAUSS_NEWTON, CONVEXIFIED, NEWTON = 0, 1, 2
# the Newton model (then stiffened along the constraints tight at z), with its negative curvature
# scaled by these in turn until it is positive definite; then the convexified model (0)
DAMPING = (1.0, 0.5, 0.25)


@njit(cache=True)
def objective(z, free, hold, tail, head, targets, previous, q, r, Te, X, res, inc):
    """J(z) of SPEC §3; fills the features X (Np, m, 2), residuals res (Np, m) and increments inc (n)."""
    Np, m = free.shape[0], free.shape[1]
    Nc = hold.shape[1]
    width = z.size // Nc
    V = np.zeros((Nc, m, 2))
    for j in range(Nc):
        base = j * width
        for e in range(m):
            for d in range(2):
                v = 0.0
                if head[e] >= 0:
                    v += z[base + 2 * head[e] + d]
                if tail[e] >= 0:
                    v -= z[base + 2 * tail[e] + d]
                V[j, e, d] = Te * v
    track = 0.0
    for k in range(Np):
        for e in range(m):
            x0 = free[k, e, 0]
            x1 = free[k, e, 1]
            for j in range(Nc):
                h = hold[k, j]
                if h != 0.0:
                    x0 += h * V[j, e, 0]
                    x1 += h * V[j, e, 1]
            X[k, e, 0] = x0
            X[k, e, 1] = x1
            rr = targets[e] - x0 * x0 - x1 * x1
            res[k, e] = rr
            track += rr * rr
    rate = 0.0
    for i in range(z.size):
        before = previous[i] if i < width else z[i - width]
        inc[i] = z[i] - before
        rate += inc[i] * inc[i]
    return q * track + r * rate


@njit(cache=True)
def edge_terms(X, res, hold, curvature, alpha):
    """Per edge and input pair: ``W[j, e] = Σ_k M[k, j] r_ke x_e(k)`` (the gradient's sums) and
    ``C[j, l, e] = Σ_k M[k, j] M[k, l] (8 x xᵀ - 4 c I)`` as (xx, xy, yy): the Hessian's.

    ``curvature``: GAUSS_NEWTON, CONVEXIFIED or NEWTON (module docstring); for NEWTON, ``alpha``
    scales the negative curvature of the edges that are too short (``c = alpha r`` where r > 0):
    1 is the exact Hessian, 0 the convexified model."""
    Np, m = X.shape[0], X.shape[1]
    Nc = hold.shape[1]
    W = np.zeros((Nc, m, 2))
    C = np.zeros((Nc, Nc, m, 3))
    for k in range(Np):
        for e in range(m):
            x0 = X[k, e, 0]
            x1 = X[k, e, 1]
            rr = res[k, e]
            c = 0.0
            if curvature == 2:
                c = rr if rr < 0.0 else alpha * rr
            elif curvature == 1 and rr < 0.0:
                c = rr
            for j in range(Nc):
                hj = hold[k, j]
                if hj == 0.0:
                    continue
                W[j, e, 0] += hj * rr * x0
                W[j, e, 1] += hj * rr * x1
                for l in range(Nc):
                    w = hj * hold[k, l]
                    if w == 0.0:
                        continue
                    C[j, l, e, 0] += w * (8.0 * x0 * x0 - 4.0 * c)
                    C[j, l, e, 1] += w * (8.0 * x0 * x1)
                    C[j, l, e, 2] += w * (8.0 * x1 * x1 - 4.0 * c)
    return W, C


@njit(cache=True)
def model(X, res, inc, hold, tail, head, q, r, Te, curvature, lookup, H, g, alpha=1.0):
    """Gradient g (n) and Hessian model (into H through ``lookup``) at the point of X, res, inc.

    ``curvature`` and ``alpha``: see :func:`edge_terms`. H is zeroed first.
    """
    m = X.shape[1]
    Nc = hold.shape[1]
    n = inc.size
    width = n // Nc
    H[:] = 0.0
    for i in range(n):
        has_next = i + width < n
        g[i] = 2.0 * r * (inc[i] - (inc[i + width] if has_next else 0.0))
        s = lookup[i, i]
        if s >= 0:
            H[s] += 2.0 * r * (2.0 if has_next else 1.0)
        if has_next:
            s = lookup[i, i + width]
            if s >= 0:
                H[s] -= 2.0 * r
            s = lookup[i + width, i]
            if s >= 0:
                H[s] -= 2.0 * r
    W, C = edge_terms(X, res, hold, curvature, alpha)
    scale_g = -4.0 * q * Te
    scale_h = q * Te * Te
    ends = np.empty(2, np.int64)
    signs = np.array([1.0, -1.0])
    for e in range(m):
        ends[0] = head[e]
        ends[1] = tail[e]
        for a in range(2):
            fa = ends[a]
            if fa < 0:
                continue
            for j in range(Nc):
                row = j * width + 2 * fa
                g[row] += scale_g * signs[a] * W[j, e, 0]
                g[row + 1] += scale_g * signs[a] * W[j, e, 1]
            for b in range(2):
                fb = ends[b]
                if fb < 0:
                    continue
                sign = scale_h * signs[a] * signs[b]
                for j in range(Nc):
                    row = j * width + 2 * fa
                    for l in range(Nc):
                        col = l * width + 2 * fb
                        cxx, cxy, cyy = C[j, l, e, 0], C[j, l, e, 1], C[j, l, e, 2]
                        s = lookup[row, col]
                        if s >= 0:
                            H[s] += sign * cxx
                        s = lookup[row, col + 1]
                        if s >= 0:
                            H[s] += sign * cxy
                        s = lookup[row + 1, col]
                        if s >= 0:
                            H[s] += sign * cxy
                        s = lookup[row + 1, col + 1]
                        if s >= 0:
                            H[s] += sign * cyy


@njit(cache=True)
def model_blocks(X, res, inc, hold, tail, head, q, r, Te, curvature, alpha, position, edge_slot, diag, off, g):
    """:func:`model` into block storage (:mod:`relaxmpc.kernels.blocks`): ``diag[k]`` the full
    block of the follower eliminated k-th (local variable ``2 j + d``), ``off[s]`` the block of
    an edge between followers (rows: the follower eliminated later). Both are zeroed first."""
    m = X.shape[1]
    Nc = hold.shape[1]
    n = inc.size
    width = n // Nc
    diag[:] = 0.0
    off[:] = 0.0
    for i in range(n):
        has_next = i + width < n
        g[i] = 2.0 * r * (inc[i] - (inc[i + width] if has_next else 0.0))
        j, rest = i // width, i % width
        k, d = position[rest // 2], rest % 2
        diag[k, 2 * j + d, 2 * j + d] += 2.0 * r * (2.0 if has_next else 1.0)
        if has_next:
            diag[k, 2 * j + d, 2 * j + 2 + d] -= 2.0 * r
            diag[k, 2 * j + 2 + d, 2 * j + d] -= 2.0 * r
    W, C = edge_terms(X, res, hold, curvature, alpha)
    scale_g = -4.0 * q * Te
    scale_h = q * Te * Te
    for e in range(m):
        fh, ft = head[e], tail[e]
        for a in range(2):
            fa = fh if a == 0 else ft
            if fa < 0:
                continue
            sa = 1.0 if a == 0 else -1.0
            for j in range(Nc):
                row = j * width + 2 * fa
                g[row] += scale_g * sa * W[j, e, 0]
                g[row + 1] += scale_g * sa * W[j, e, 1]
            ka = position[fa]
            for j in range(Nc):  # the follower's own block
                for l in range(Nc):
                    diag[ka, 2 * j, 2 * l] += scale_h * C[j, l, e, 0]
                    diag[ka, 2 * j, 2 * l + 1] += scale_h * C[j, l, e, 1]
                    diag[ka, 2 * j + 1, 2 * l] += scale_h * C[j, l, e, 1]
                    diag[ka, 2 * j + 1, 2 * l + 1] += scale_h * C[j, l, e, 2]
        s = edge_slot[e]
        if s < 0:
            continue
        # the coupling block -scale_h C: C is symmetric in (j, l) and in the 2 x 2 part, so the
        # block reads the same whichever end's rows it holds
        B = off[s]
        for j in range(Nc):
            for l in range(Nc):
                B[2 * j, 2 * l] -= scale_h * C[j, l, e, 0]
                B[2 * j, 2 * l + 1] -= scale_h * C[j, l, e, 1]
                B[2 * j + 1, 2 * l] -= scale_h * C[j, l, e, 1]
                B[2 * j + 1, 2 * l + 1] -= scale_h * C[j, l, e, 2]


@njit(cache=True)
def stiffen_blocks(z, inc, v_lim, rate, width, tol, weight, position, diag):
    """:func:`stiffen_active` on block storage (all the added terms lie in diagonal blocks)."""
    count = 0
    for i in range(z.size):
        j, rest = i // width, i % width
        k, d = position[rest // 2], rest % 2
        a = 2 * j + d
        if abs(z[i]) >= v_lim - tol:
            diag[k, a, a] += weight
            count += 1
        if abs(inc[i]) >= rate - tol:
            diag[k, a, a] += weight
            if j >= 1:
                diag[k, a - 2, a - 2] += weight
                diag[k, a, a - 2] -= weight
                diag[k, a - 2, a] -= weight
            count += 1
    return count


@njit(cache=True)
def rate_feasible(step, inc, rate, width, tol):
    """Whether ``|inc + D step| <= rate`` (D the increment operator, ``width`` = 2 (N-1))."""
    for i in range(step.size):
        d = step[i] - (step[i - width] if i >= width else 0.0)
        value = inc[i] + d
        if value > rate + tol or value < -rate - tol:
            return False
    return True


@njit(cache=True)
def free_step(H, g, lo, hi, inc, rate, width, tol):
    """The unconstrained minimizer of ``gᵀδ + δᵀHδ/2`` and whether it satisfies the QP's bounds.

    Returns ``(positive_definite, feasible, step, L)`` (L the Cholesky factor of H). When H is
    positive definite and the step lies in
    ``lo <= δ <= hi`` and ``|inc + Dδ| <= rate`` (to ``tol``; ``width`` = 2 (N-1)), it is the QP's
    exact solution.
    """
    n = g.size
    step = np.zeros(n)
    try:
        L = np.linalg.cholesky(H)
    except Exception:  # noqa: BLE001 - numba raises a generic error for an indefinite matrix
        return False, False, step, np.zeros((n, n))
    y = np.empty(n)
    for i in range(n):  # L y = -g
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ δ = y
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * step[k]
        step[i] = s / L[i, i]
    for i in range(n):
        if step[i] < lo[i] - tol or step[i] > hi[i] + tol:
            return True, False, step, L
    return True, rate_feasible(step, inc, rate, width, tol), step, L


@njit(cache=True)
def stiffen_active(z, inc, v_lim, rate, width, tol, weight, lookup, H):
    """Add ``weight * a aᵀ`` to H for every constraint tight at z (normal a: a unit vector for
    ``|z_i| <= v_lim``, a row of D for ``|inc_i| <= rate``); returns how many.

    While those constraints stay active the step has ``aᵀδ = 0``, so the QP's solution is
    unchanged; the added curvature only makes the model convex in directions that the
    constraints block (an exact Hessian is often indefinite at a constrained optimum but
    positive definite on the free subspace).
    """
    count = 0
    for i in range(z.size):
        if abs(z[i]) >= v_lim - tol:
            s = lookup[i, i]
            if s >= 0:
                H[s] += weight
            count += 1
        if abs(inc[i]) >= rate - tol:
            s = lookup[i, i]
            if s >= 0:
                H[s] += weight
            if i >= width:
                j = i - width
                s = lookup[j, j]
                if s >= 0:
                    H[s] += weight
                s = lookup[i, j]
                if s >= 0:
                    H[s] -= weight
                s = lookup[j, i]
                if s >= 0:
                    H[s] -= weight
            count += 1
    return count


@njit(cache=True)
def least_distance(L, g, width, A, f):
    """The step QP as a least-distance problem in ``w = Lᵀδ`` (H = LLᵀ):

        min ½|w|² + fᵀw,   f = L⁻¹g,   subject to the rows of A = [L⁻ᵀ; D L⁻ᵀ] (2n x n),

    which is what a dual active-set solver works on; A and f are written in place.
    """
    n = g.size
    for i in range(n):  # f = L⁻¹ g
        s = g[i]
        for k in range(i):
            s -= L[i, k] * f[k]
        f[i] = s / L[i, i]
    # rows of L⁻ᵀ: solve Lᵀ X = I column by column; X = L⁻ᵀ is upper triangular
    for c in range(n):
        for i in range(n - 1, -1, -1):
            s = 1.0 if i == c else 0.0
            for k in range(i + 1, n):
                s -= L[k, i] * A[k, c]
            A[i, c] = s / L[i, i]
    for i in range(n):
        for c in range(n):
            A[n + i, c] = A[i, c] - (A[i - width, c] if i >= width else 0.0)


@njit(cache=True)
def trial_point(z, step, H, g, v_lim, rate, previous, width):
    """``z + step`` clipped to ``|z| <= v_lim`` (removes rounding outside active bounds); returns
    ``(z_new, step, predicted decrease -(gᵀδ + ½δᵀHδ), max |δ|, rate violation)``."""
    n = z.size
    z_new = np.empty(n)
    delta = np.empty(n)
    for i in range(n):
        value = z[i] + step[i]
        if value > v_lim:
            value = v_lim
        elif value < -v_lim:
            value = -v_lim
        z_new[i] = value
        delta[i] = value - z[i]
    model = 0.0
    size = 0.0
    for i in range(n):
        hd = 0.0
        for k in range(n):
            hd += H[i, k] * delta[k]
        model += delta[i] * (g[i] + 0.5 * hd)
        if abs(delta[i]) > size:
            size = abs(delta[i])
    violation = 0.0
    for i in range(n):
        before = previous[i] if i < width else z_new[i - width]
        excess = abs(z_new[i] - before) - rate
        if excess > violation:
            violation = excess
    return z_new, delta, -model, size, violation


@njit(cache=True)
def step_bounds(z, inc, v_lim, rate, radius, upper, lower):
    """Bounds of the step QP: ``upper[:n], lower[:n]`` for δ (input box ∩ trust region),
    ``upper[n:], lower[n:]`` for Dδ (rate limits about the current increments)."""
    n = z.size
    for i in range(n):
        upper[i] = min(v_lim - z[i], radius)
        lower[i] = max(-v_lim - z[i], -radius)
        upper[n + i] = rate - inc[i]
        lower[n + i] = -rate - inc[i]


@njit(cache=True)
def prepare_dense_step(z, X, res, inc, hold, tail, head, q, r, Te, v_lim, rate, radius, curvature,
                       lookup, H, g, upper, lower, A, f, tol, active_tol, least_distance_form):
    """One dense SCP iteration up to the QP: bounds, model, and either the closed-form step or the
    least-distance data for DAQP.

    The Newton model is used when it is positive definite, else stiffened along the constraints
    tight at z (:func:`stiffen_active`), with its negative curvature scaled by ``DAMPING`` in turn
    until one of them is; else the convexified model replaces it. Returns
    ``(curvature used, inside, step)``: with ``inside`` the unconstrained minimizer is feasible and
    ``step`` is the QP's solution; otherwise, if ``least_distance_form``, ``A``, ``f`` hold the
    least-distance problem.
    """
    n = z.size
    width = n // hold.shape[1]
    step_bounds(z, inc, v_lim, rate, radius, upper, lower)
    lo = lower[:n]
    hi = upper[:n]
    Hm = H.reshape((n, n))
    used = curvature
    if curvature != NEWTON:
        model(X, res, inc, hold, tail, head, q, r, Te, curvature, lookup, H, g, 1.0)
        definite, inside, step, L = free_step(Hm, g, lo, hi, inc, rate, width, tol)
    else:
        definite = False
        for alpha in DAMPING:
            model(X, res, inc, hold, tail, head, q, r, Te, NEWTON, lookup, H, g, alpha)
            definite, inside, step, L = free_step(Hm, g, lo, hi, inc, rate, width, tol)
            if definite:
                break
            weight = 1.0
            for i in range(n):
                weight = max(weight, abs(Hm[i, i]))
            if stiffen_active(z, inc, v_lim, rate, width, active_tol, weight, lookup, H) > 0:
                definite, inside, step, L = free_step(Hm, g, lo, hi, inc, rate, width, tol)
                if definite:
                    break
        if not definite:
            used = CONVEXIFIED
            model(X, res, inc, hold, tail, head, q, r, Te, CONVEXIFIED, lookup, H, g, 0.0)
            definite, inside, step, L = free_step(Hm, g, lo, hi, inc, rate, width, tol)
    if definite and not inside and least_distance_form:
        least_distance(L, g, width, A, f)
    return used, definite, inside, step


@njit(cache=True)
def advance(z, step, basis, H, g, v_lim, rate, free, hold, tail, head, targets, previous, q, r, Te,
            X, res, inc):
    """The trial point of a step: :func:`trial_point`, then its objective (into X, res, inc).
    ``basis`` (2n x n, else 0 x n) maps a least-distance solution w to the step ``basis[:n] w``.
    Returns ``(z_new, step, predicted, max |step|, rate violation, J_new)``."""
    n = z.size
    width = n // hold.shape[1]
    if basis.shape[0] > 0:
        step = basis[:n] @ step
    z_new, delta, predicted, size, violation = trial_point(z, step, H.reshape((n, n)), g, v_lim, rate,
                                                           previous, width)
    J_new = objective(z_new, free, hold, tail, head, targets, previous, q, r, Te, X, res, inc)
    return z_new, delta, predicted, size, violation, J_new


@njit(cache=True)
def box_violation(z, previous, v_lim, rate, width):
    """Largest violation of ``|z| <= v_lim`` and ``|Δu| <= rate`` (box input set; 0 when feasible)."""
    worst = 0.0
    for i in range(z.size):
        worst = max(worst, abs(z[i]) - v_lim)
        before = previous[i] if i < width else z[i - width]
        worst = max(worst, abs(z[i] - before) - rate)
    return worst


def warm_up() -> None:
    """Compile (first run) or load (cached) every kernel on a tiny problem, so that the first
    solve of a process is not charged for it (~0.2 s from the cache)."""
    Np, Nc, m, n = 2, 1, 1, 2
    z, inc, g, f = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    free, X = np.ones((Np, m, 2)), np.zeros((Np, m, 2))
    res = np.zeros((Np, m))
    hold = np.ones((Np, Nc))
    tail, head = np.array([-1], dtype=np.int64), np.array([0], dtype=np.int64)
    lookup = np.arange(n * n, dtype=np.int64).reshape(n, n)
    H = np.zeros(n * n)
    upper, lower, A = np.zeros(2 * n), np.zeros(2 * n), np.zeros((2 * n, n))
    objective(z, free, hold, tail, head, np.ones(m), z, 1.0, 1.0, 0.1, X, res, inc)
    model(X, res, inc, hold, tail, head, 1.0, 1.0, 0.1, NEWTON, lookup, H, g, 1.0)
    prepare_dense_step(z, X, res, inc, hold, tail, head, 1.0, 1.0, 0.1, 1.0, 1.0, 1.0, NEWTON, lookup, H, g,
                       upper, lower, A, f, 1e-12, 1e-9, True)
    advance(z, z, A, H, g, 1.0, 1.0, free, hold, tail, head, np.ones(m), z, 1.0, 1.0, 0.1, X, res, inc)
    step_bounds(z, inc, 1.0, 1.0, 1.0, upper, lower)
    stiffen_active(z, inc, 1.0, 1.0, n, 1e-9, 1.0, lookup, H)
    box_violation(z, z, 1.0, 1.0, n)


def edge_endpoints(edges: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Follower index of each edge's two robots (-1: the leader), as the kernels take them."""
    tail = np.array([a - 1 for a, _ in edges], dtype=np.int64)
    head = np.array([b - 1 for _, b in edges], dtype=np.int64)
    return tail, head


def objective_function(problem, parts):
    """``J(z)`` of a paper distance problem (:class:`~relaxmpc.modelling.problems.DistanceParts`) through
    :func:`objective`, with its buffers allocated once."""
    tail, head = edge_endpoints(parts.edges)
    hold = np.ascontiguousarray(problem.hold)
    free = parts.free_features
    targets = parts.squared_targets
    previous = np.ascontiguousarray(problem.previous_inputs[1:].reshape(-1))
    q, r, Te = parts.q, parts.r, problem.sample_time
    X, res, inc = np.empty_like(free), np.empty(free.shape[:2]), np.empty(problem.n_vars)

    def J(z):
        return float(objective(np.ascontiguousarray(z, dtype=float), free, hold, tail, head, targets, previous,
                               q, r, Te, X, res, inc))

    return J
