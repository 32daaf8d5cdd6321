"""The compiled SCP step on block storage, and the trust-region iteration compiled around it.

For the paper's distance problem with box input limits every part of an SCP iteration is a
compiled kernel: the model choice (:func:`choose_model`), the step QP (:func:`step_qp`: the
unconstrained minimizer, the predicted active set, the interior-point method with an exact
polish), the trial point and the trust-region rules. :class:`relaxmpc.solvers.step_native.NativeDistanceStep`
calls the first two from the Python loop (:func:`relaxmpc.solvers.trust_region.run`);
:func:`run_loop` runs the whole iteration in one call. They give the same iterates (a test); the
compiled loop exists because at N = 3 the Python loop's bookkeeping cost 13 of the 17 µs of an
iteration, and the default three-start SCP runs ~25 of them.

The trust-region rules (:func:`ratio_rule`, :func:`converged_rule`) are the ones
:mod:`relaxmpc.solvers.trust_region` applies; it calls these functions.
"""

from __future__ import annotations

import numpy as np

from . import activeset, blocks, dual, interior
from .distance import CONVEXIFIED, DAMPING, NEWTON, box_violation, model_blocks, njit, objective, stiffen_blocks

FEASIBILITY_TOL = 1e-12  # the unconstrained minimizer is the QP's solution within this
ACTIVE_TOL = 1e-6  # a constraint this close to its bound counts as tight (and is stiffened)
ROUNDING_TOL = 1e-12  # rate-limit excess accepted as rounding (magnitudes are clipped exactly)
INTERIOR_LOOSE = 1e-4  # the interior-point method's tolerance before its active set is checked ...
INTERIOR_TIGHT = 1e-12  # ... and on its last attempt (it stops earlier at rounding level)
POLISH_CORRECTIONS = 4
DUAL_MAX_VARS = 64  # up to this size the dual active-set method solves the QP (dense, exact) when ...
SMALL_CORRECTIONS = 1  # ... the previous QP's active set, with this many corrections, is not optimal
EXTEND_RATIO = 1.5  # actual decrease over predicted above which an accepted step is extended ...
EXTEND_MAX = 1024.0  # ... by doubling, at most this far

# step_qp's paths
CLOSED_FORM, ACTIVE_SET, INTERIOR_POLISHED, INTERIOR, DUAL, FAILED = 0, 1, 2, 3, 4, -1
PATHS = ("closed_form", "active_set", "interior_polished", "interior", "dual")
# run_loop's end states
CONVERGED, COLLAPSED, ITERATION_LIMIT, HANDOVER, DOMINATED = 0, 1, 2, 3, 4
BASIN = 1e-3  # a start this close (max norm, m/s) to the incumbent's solution is in its basin
LOCAL_RATIO = 0.1  # |rho - 1| below this: the model is accurate (the local, Newton regime) ...


@njit(cache=True)
def ratio_rule(rho0, rho1, rho2, shrink, grow, feasible, predicted, actual, radius, step, max_radius):
    """``(accepted, new radius)`` from the ratio of actual to predicted decrease: reject below
    rho0, shrink below rho1, grow above rho2. From an infeasible start the step is accepted and
    the radius kept."""
    if predicted > 0:
        rho = actual / predicted
    else:
        rho = 1.0 if actual >= 0 else -np.inf
    if not feasible:
        return True, radius
    if rho < rho1:
        radius = shrink * min(radius, step)
    elif rho > rho2:
        radius = min(max_radius, max(radius, grow * step))
    return rho >= rho0, radius


@njit(cache=True)
def converged_rule(tol_decrease, tol_step, feasible, predicted, step, objective):
    """Stop: the QP predicts less decrease than ``tol_decrease * max(1, J)`` and the step is
    shorter than ``tol_step`` (from a feasible iterate)."""
    return feasible and predicted <= tol_decrease * max(1.0, objective) and step <= tol_step


@njit(cache=True)
def _factor(diag, off, fdiag, foff, colptr, rows, slot, full):
    fdiag[:] = diag
    foff[:] = off
    return blocks.cholesky(fdiag, foff, colptr, rows, slot, full)


@njit(cache=True)
def choose_model(X, res, inc, z, hold, tail, head, q, r, Te, curvature, v_lim, rate, position, edge_slot, colptr,
                 rows, slot, diag, off, g, fdiag, foff, full):
    """Fill diag, off, g with the model at z: the Newton model when it is positive definite, else
    stiffened along the constraints tight at z, with its negative curvature scaled by
    ``DAMPING`` in turn until one of them is; else the convexified model. Returns whether the
    H left is positive definite (its factor is then in fdiag, foff)."""
    width = z.size // hold.shape[1]
    if curvature != NEWTON:
        model_blocks(X, res, inc, hold, tail, head, q, r, Te, curvature, 1.0, position, edge_slot, diag, off, g)
        return _factor(diag, off, fdiag, foff, colptr, rows, slot, full)
    for alpha in DAMPING:
        model_blocks(X, res, inc, hold, tail, head, q, r, Te, NEWTON, alpha, position, edge_slot, diag, off, g)
        if _factor(diag, off, fdiag, foff, colptr, rows, slot, full):
            return True
        weight = 1.0
        for k in range(diag.shape[0]):
            for a in range(diag.shape[1]):
                weight = max(weight, abs(diag[k, a, a]))
        if stiffen_blocks(z, inc, v_lim, rate, width, ACTIVE_TOL, weight, position, diag) > 0 and \
                _factor(diag, off, fdiag, foff, colptr, rows, slot, full):
            return True
    model_blocks(X, res, inc, hold, tail, head, q, r, Te, CONVEXIFIED, 0.0, position, edge_slot, diag, off, g)
    return _factor(diag, off, fdiag, foff, colptr, rows, slot, full)


@njit(cache=True)
def step_qp(diag, off, fdiag, foff, g, lo, hi, dlo, dhi, colptr, rows, slot, structural, zindex, position, full,
            width, act, has_act, rdiag, roff, kdiag, koff):
    """The step QP's solution for a positive definite H (factor in fdiag, foff): ``(path, step,
    working set, face solves, interior-point iterations)``, path one of

    * CLOSED_FORM: the unconstrained minimizer is feasible;
    * ACTIVE_SET: the working set ``act`` (the previous QP's, or the constraints tight at z when
      ``has_act`` is False) is optimal after at most a few corrections;
    * DUAL: (up to ``DUAL_MAX_VARS`` variables) the dual active-set method's solution;
    * INTERIOR_POLISHED: the interior-point method to ``INTERIOR_LOOSE``, its active set then
      checked as above (exact), or the same to ``INTERIOR_TIGHT``;
    * INTERIOR: the interior-point solution itself;
    * FAILED: none of these (the caller solves the QP another way)."""
    n = g.size
    F, b = zindex.shape[0], zindex.shape[1]
    x = np.empty((F, b))
    for k in range(F):
        for l in range(b):
            x[k, l] = -g[zindex[k, l]]
    blocks.solve(fdiag, foff, colptr, rows, full, x)
    step = np.empty(n)
    for k in range(F):
        for l in range(b):
            step[zindex[k, l]] = x[k, l]
    feasible = True
    for i in range(n):
        d = step[i] - (step[i - width] if i >= width else 0.0)
        if step[i] > hi[i] + FEASIBILITY_TOL or step[i] < lo[i] - FEASIBILITY_TOL or \
                d > dhi[i] + FEASIBILITY_TOL or d < dlo[i] - FEASIBILITY_TOL:
            feasible = False
            break
    if feasible:
        return CLOSED_FORM, step, act, 0, 0
    faces = 0
    if n <= DUAL_MAX_VARS:
        if has_act:  # a right prediction costs one face solve
            ok, step, act2, faces = activeset.solve_predicted(diag, off, colptr, rows, slot, structural, zindex,
                                                              position, g, lo, hi, dlo, dhi, act, width, rdiag,
                                                              roff, SMALL_CORRECTIONS)
            if ok:
                return ACTIVE_SET, step, act2, faces, 0
        # ... else the dual active-set method from the factor in hand, in elimination order
        L = np.zeros((n, n))
        for k in range(F):
            for a in range(b):
                for c in range(a + 1):
                    L[k * b + a, k * b + c] = fdiag[k, a, c]
            for s_ in range(colptr[k], colptr[k + 1]):
                i = rows[s_]
                for a in range(b):
                    for c in range(b):
                        L[i * b + a, k * b + c] = foff[s_, a, c]
        at = np.empty(n, np.int64)
        gs = np.empty(n)
        for k in range(F):
            for l in range(b):
                at[zindex[k, l]] = k * b + l
                gs[k * b + l] = g[zindex[k, l]]
        ok, step, rows4 = dual.solve_dense(L, gs, lo, hi, dlo, dhi, width, at)
        if ok:
            for i in range(n):
                act[i] = 1 if rows4[n + i] else (-1 if rows4[i] else 0)
                act[n + i] = 1 if rows4[3 * n + i] else (-1 if rows4[2 * n + i] else 0)
            return DUAL, step, act, faces, 0
    if not has_act:
        act = activeset.predict_active(np.zeros(n), lo, hi, dlo, dhi, width)
    ok, step, act, more = activeset.solve_predicted(diag, off, colptr, rows, slot, structural, zindex, position, g,
                                                    lo, hi, dlo, dhi, act, width, rdiag, roff, activeset.CORRECTIONS)
    faces += more
    if ok:
        return ACTIVE_SET, step, act, faces, 0
    iterations = 0
    for tol in (INTERIOR_LOOSE, INTERIOR_TIGHT):
        status, xi, guess, its = interior.solve_qp(diag, off, colptr, rows, slot, structural, zindex, position, g,
                                                   lo, hi, dlo, dhi, width, kdiag, koff, tol,
                                                   interior.MAX_ITERATIONS)
        iterations += its
        if status != 1 and status != 2:
            continue
        ok, step, polished, more = activeset.solve_predicted(diag, off, colptr, rows, slot, structural, zindex,
                                                             position, g, lo, hi, dlo, dhi, guess, width, rdiag,
                                                             roff, POLISH_CORRECTIONS)
        faces += more
        if ok:
            return INTERIOR_POLISHED, step, polished, faces, iterations
        if tol == INTERIOR_TIGHT:
            return INTERIOR, xi, activeset.predict_active(xi, lo, hi, dlo, dhi, width), faces, iterations
    return FAILED, step, act, faces, iterations


@njit(cache=True)
def step_bounds(z, inc, v_lim, rate, radius, lo, hi, dlo, dhi):
    """Bounds of the step QP: δ in the input box and the trust region, Dδ in the rate limits."""
    for i in range(z.size):
        hi[i] = min(v_lim - z[i], radius)
        lo[i] = max(-v_lim - z[i], -radius)
        dhi[i] = rate - inc[i]
        dlo[i] = -rate - inc[i]


@njit(cache=True)
def run_loop(z, free, hold, tail, head, targets, previous, q, r, Te, v_lim, rate, curvature, position, edge_slot,
             colptr, rows, slot, structural, zindex, full, diag, off, fdiag, foff, rdiag, roff, kdiag, koff,
             g, radius, max_radius, min_radius, rho0, rho1, rho2, shrink, grow, tol_decrease, tol_step,
             max_iterations, history, counts, incumbent_z, incumbent_J):
    """The trust-region iteration of :func:`relaxmpc.solvers.trust_region.run`, all compiled:
    ``(end state, z, J, iterations, radius)``. From an infeasible z the first step uses the
    non-binding radius ``v_lim + max|z| + 1`` and is accepted whatever J does (it restores
    feasibility). ``history`` (max_iterations + 1,
    7) receives (iteration, objective, predicted, actual, radius, step, accepted) rows; counts
    (7) the steps per path of :func:`step_qp` (5), face solves, interior-point iterations.

    End state HANDOVER: the next step needs what only the Python loop does (a QP that every
    compiled way failed, or a repair of a trial point): the caller continues from z and
    ``radius`` there.

    End state DOMINATED (multi-start, with an incumbent solution ``incumbent_z`` of value
    ``incumbent_J``; pass ``inf`` for none): this start cannot end below the incumbent, because
    an accepted iterate came within ``BASIN`` of the incumbent's solution (the same basin: it
    converges to that point), or the model is accurate at the iterate (``|rho - 1| <
    LOCAL_RATIO``, the Newton regime, where the remaining decrease is about the predicted one)
    and J minus twice the predicted decrease is still above the incumbent."""
    n = z.size
    width = n // hold.shape[1]
    Np, m = free.shape[0], free.shape[1]
    X, res, inc = np.empty((Np, m, 2)), np.empty((Np, m)), np.empty(n)
    X2, res2, inc2 = np.empty((Np, m, 2)), np.empty((Np, m)), np.empty(n)
    X3, res3, inc3 = np.empty((Np, m, 2)), np.empty((Np, m)), np.empty(n)
    lo, hi, dlo, dhi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    z = z.copy()
    J = objective(z, free, hold, tail, head, targets, previous, q, r, Te, X, res, inc)
    history[0, 0], history[0, 1], history[0, 2], history[0, 3] = 0.0, J, np.nan, np.nan
    history[0, 4], history[0, 5], history[0, 6] = radius, 0.0, 1.0
    act = np.zeros(2 * n, np.int8)
    has_act = False
    F, b = zindex.shape[0], zindex.shape[1]
    xb, Hx = np.empty((F, b)), np.empty((F, b))
    feasible = box_violation(z, previous, v_lim, rate, width) <= 1e-9
    for it in range(1, max_iterations + 1):
        if feasible:
            used_radius = radius
        else:
            used_radius = v_lim + 1.0
            for i in range(n):
                used_radius = max(used_radius, v_lim + abs(z[i]) + 1.0)
        step_bounds(z, inc, v_lim, rate, used_radius, lo, hi, dlo, dhi)
        if not choose_model(X, res, inc, z, hold, tail, head, q, r, Te, curvature, v_lim, rate, position, edge_slot,
                            colptr, rows, slot, diag, off, g, fdiag, foff, full):
            return HANDOVER, z, J, it - 1, radius
        path, step, new_act, faces, its = step_qp(diag, off, fdiag, foff, g, lo, hi, dlo, dhi, colptr, rows, slot,
                                                  structural, zindex, position, full, width, act, has_act, rdiag,
                                                  roff, kdiag, koff)
        counts[5] += faces
        counts[6] += its
        if path == FAILED:
            return HANDOVER, z, J, it - 1, radius
        counts[path] += 1
        if path == CLOSED_FORM:
            has_act = False
        else:
            act, has_act = new_act, True
        # trial point: clipped to the box (rounding), its model decrease and size
        z_new = np.empty(n)
        size = 0.0
        for i in range(n):
            z_new[i] = min(v_lim, max(-v_lim, z[i] + step[i]))
            step[i] = z_new[i] - z[i]
            size = max(size, abs(step[i]))
        if box_violation(z_new, previous, v_lim, rate, width) > ROUNDING_TOL:
            return HANDOVER, z, J, it - 1, radius
        for k in range(F):
            for l in range(b):
                xb[k, l] = step[zindex[k, l]]
        blocks.product(diag, off, colptr, rows, structural, xb, Hx)
        model = 0.0
        for k in range(F):
            for l in range(b):
                i = zindex[k, l]
                model += step[i] * (g[i] + 0.5 * Hx[k, l])
        predicted = -model
        if converged_rule(tol_decrease, tol_step, feasible, predicted, size, J):
            history[it, 0], history[it, 1], history[it, 2], history[it, 3] = it, J, predicted, np.nan
            history[it, 4], history[it, 5], history[it, 6] = used_radius, size, 0.0
            return CONVERGED, z, J, it, radius
        J_new = objective(z_new, free, hold, tail, head, targets, previous, q, r, Te, X2, res2, inc2)
        actual = J - J_new
        if feasible and predicted > 0 and actual >= EXTEND_RATIO * predicted:
            tau = 2.0
            while tau * size <= used_radius and tau <= EXTEND_MAX:
                z_ext = z + tau * step
                if box_violation(z_ext, previous, v_lim, rate, width) > ROUNDING_TOL:
                    break
                J_ext = objective(z_ext, free, hold, tail, head, targets, previous, q, r, Te, X3, res3, inc3)
                if not J_ext < J_new:
                    break
                z_new, J_new = z_ext, J_ext
                X2, X3, res2, res3, inc2, inc3 = X3, X2, res3, res2, inc3, inc2
                tau *= 2.0
            if tau > 2.0:
                size *= tau / 2.0
                actual = J - J_new
        accepted, radius = ratio_rule(rho0, rho1, rho2, shrink, grow, feasible, predicted, actual, radius, size,
                                      max_radius)
        history[it, 0], history[it, 1], history[it, 2], history[it, 3] = it, J_new if accepted else J, predicted, actual
        history[it, 4], history[it, 5], history[it, 6] = used_radius, size, 1.0 if accepted else 0.0
        if accepted:
            z, J = z_new, J_new
            X, X2, res, res2, inc, inc2 = X2, X, res2, res, inc2, inc
            feasible = True
            if incumbent_J < np.inf:
                near = True
                for i in range(n):
                    if abs(z[i] - incumbent_z[i]) > BASIN:
                        near = False
                        break
                local = predicted > 0 and abs(actual / predicted - 1.0) < LOCAL_RATIO
                if near or (local and J - 2.0 * predicted > incumbent_J):
                    return DOMINATED, z, J, it, radius
        if radius < min_radius:
            return COLLAPSED, z, J, it, radius
    return ITERATION_LIMIT, z, J, max_iterations, radius


def warm_up() -> None:
    """Compile (or load) the kernels on a three-robot example."""
    lay = blocks.block_layout(3, ((0, 1), (0, 2), (1, 2)), 1)
    b, F = lay.block, lay.n_followers
    n = F * b
    Np, m = 2, 3
    free = np.ones((Np, m, 2))
    hold = np.ones((Np, 1))
    tail = np.array([-1, -1, 0], dtype=np.int64)
    head = np.array([0, 1, 1], dtype=np.int64)
    diag, off = np.zeros((F, b, b)), np.zeros((lay.n_off, b, b))
    work = [np.zeros_like(a) for _ in range(3) for a in (diag, off)]
    history = np.zeros((6, 7))
    run_loop(np.zeros(n), free, hold, tail, head, np.ones(m), np.zeros(n), 1.0, 0.1, 0.1, 1.0, 0.5, NEWTON,
             lay.position, lay.edge_slot, lay.colptr, lay.rows, lay.slot, lay.structural, lay.zindex, lay.full,
             diag, off, *work, np.zeros(n), 1.0, 2.0, 1e-9, 0.01, 0.25, 0.75, 0.5, 2.0, 1e-12, 1e-6, 5, history,
             np.zeros(7, dtype=np.int64), np.zeros(n), np.inf)
