"""The SCP trust-region iteration, compiled, for problems whose parts are all compiled
(:mod:`relaxmpc.kernels.evaluate`) on a block route (:mod:`relaxmpc.kernels.chain`).

It is :func:`relaxmpc.solvers.trust_region.run` over :class:`relaxmpc.solvers.step.StructuredStep`
without the Python round trips (at N = 3 the Python loop's bookkeeping is most of an
iteration's cost): the same model choice, step QP, trial point, extension and rules, so the same
iterates (a test). Soft rows are the chain's own (a step whose
linearized rows the trust region cannot meet takes the chain's penalty path). Where a step needs
what only the Python loop has (a QP that every compiled method failed, a trial point outside the
limits beyond rounding) the loop hands over: the Python loop continues from that point on the
route's fallback.
A finite deadline (the clock of ``time.perf_counter``) is checked before every iteration, as the
Python loop does, so a time limit does not send the solve to the slower loop.

:func:`solve_from` is a whole single-start solve in one call: the start's projection onto the
input limits (:func:`project`), the penalty at the start, the buffers, :func:`run_loop` and the end
point's checks. Done from Python around the loop, these cost about as much as the loop at N = 3
(130 us against 150-230 us for the paper's states; 48 us remain around the one call).
"""

from __future__ import annotations

import sys
import time

import numpy as np

from . import blocks, chain, evaluate
from .evaluate import CONVEXIFIED, DAMPING, NEWTON
from .jit import interpreted, njit

ACTIVE_TOL = 1e-6  # an input limit this close counts as tight (and is stiffened)
ROUNDING_TOL = 1e-12  # limit excess accepted as rounding after clipping to the bounds
SCREEN_TOL = 1e-9  # rows that cannot come within this of active in the trust region are left out
GENERATION_ROUNDS = 12  # constraint-generation rounds per step
GENERATION_TOL = 1e-10  # a row's linearization above this (relative) at the step joins the QP
EXTEND_RATIO = 0.9  # actual/predicted above which the step is tried doubled
EXTEND_MAX = 8.0
BASIN = 1e-3  # an iterate this close (inf-norm) to a better start's solution is in its basin
LOCAL_RATIO = 0.1  # |rho - 1| below this: the model is accurate at the iterate (the Newton regime)
CONVERGED, COLLAPSED, ITERATION_LIMIT, HANDOVER, DOMINATED, TIME_LIMIT = 0, 1, 2, 3, 4, 5
COUNTS = 11  # run_loop's counts: steps per chain path (6), face solves, interior-point iterations, models
NOT_PROJECTED = 6  # solve_from: the start's projection onto the input limits needs the Python route
PROJECTION_TOL = 1e-12  # a start within the limits to this is used as it is

COMPILED_CLOCK = interpreted() or sys.platform.startswith("linux")
"""Whether :func:`monotonic` reads the clock of ``time.perf_counter`` inside compiled code
(Linux: ``clock_gettime(CLOCK_MONOTONIC)``); elsewhere a timed solve runs the Python loop."""

if interpreted():
    def monotonic(buffer):
        """Seconds on the clock of ``time.perf_counter``."""
        return time.perf_counter()
elif COMPILED_CLOCK:
    from numba import types

    _clock_gettime = types.ExternalFunction("clock_gettime", types.int32(types.int32, types.voidptr))

    @njit
    def monotonic(buffer):
        """Seconds on the clock of ``time.perf_counter`` (``buffer``: two int64, a timespec)."""
        _clock_gettime(1, buffer.ctypes.data)  # CLOCK_MONOTONIC
        return buffer[0] + 1e-9 * buffer[1]
else:  # pragma: no cover - no clock_gettime: the caller never passes a finite deadline
    @njit
    def monotonic(buffer):
        return 0.0


@njit
def ratio_rule(rho0, rho1, rho2, shrink, grow, feasible, predicted, actual, radius, step, max_radius):
    """``(accepted, radius)`` of the trust-region ratio test (SCvx rules): reject below rho0, shrink
    below rho1, grow above rho2; from an infeasible start the step is accepted and the radius kept."""
    if not feasible:
        return True, radius
    rho = actual / predicted if predicted > 0 else (1.0 if actual >= 0 else -1.0)
    if rho < rho1:
        radius = shrink * min(radius, step)
    elif rho > rho2:
        radius = min(max_radius, max(radius, grow * step))
    return rho >= rho0, radius


@njit
def converged_rule(tol_decrease, tol_step, feasible, predicted, step, objective):
    """Stop: the QP predicts less decrease than ``tol_decrease * max(1, J)`` and the step is
    shorter than ``tol_step`` (from a feasible iterate)."""
    return feasible and predicted <= tol_decrease * max(1.0, objective) and step <= tol_step


@njit
def _fill(z, P, S, model, costs, lay, curvature, alpha, diag, off, g, user):
    """The compiled parts' model, plus the user parts' (``user = (diag, off, g, present)``)."""
    diag[:] = 0.0
    off[:] = 0.0
    g[:] = 0.0
    evaluate.model_blocks(z, P, S, model, costs, lay, curvature, alpha, diag, off, g)
    if user[3]:
        diag += user[0]
        off += user[1]
        g += user[2]


@njit
def choose_model(z, P, S, model, costs, lay, lim, curvature, diag, off, g, fdiag, foff, user):
    """Fill diag, off, g with the model at z (the compiled cost parts, plus the user parts'
    contribution ``user = (diag, off, g, present)``): the Newton model when it is positive
    definite, else stiffened along the input limits tight at z, with its negative curvature scaled
    by ``DAMPING`` in turn until one of them is; else the convexified model. Returns ``(definite,
    kind)`` (kind 0 Newton, 1 damped, 2 convexified or the model asked for); the factor is then in
    fdiag, foff."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    lb, ub, rate = lim
    previous = model[8]
    if curvature != NEWTON:
        _fill(z, P, S, model, costs, lay, curvature, 1.0, diag, off, g, user)
        return chain.factor(diag, off, fdiag, foff, lay), 2
    for t in range(len(DAMPING)):
        alpha = DAMPING[t]
        _fill(z, P, S, model, costs, lay, np.int64(NEWTON), alpha, diag, off, g, user)
        if chain.factor(diag, off, fdiag, foff, lay):
            return True, 0 if t == 0 else 1
        weight = 1.0
        for k in range(diag.shape[0]):
            for a in range(diag.shape[1]):
                weight = max(weight, abs(diag[k, a, a]))
        if evaluate.stiffen(z, previous, lb, ub, rate, ACTIVE_TOL, weight, block_of, local_of, diag) > 0 and \
                chain.factor(diag, off, fdiag, foff, lay):
            return True, 0 if t == 0 else 1
    _fill(z, P, S, model, costs, lay, np.int64(CONVEXIFIED), 0.0, diag, off, g, user)
    return chain.factor(diag, off, fdiag, foff, lay), 2


@njit
def trial(z, step, lb, ub, previous, rate, diag, off, lay, g):
    """The trial point ``z + step`` clipped to the bounds (rounding), with its step, size, the
    model's change ``gᵀδ + ½δᵀHδ`` and the limits' violation there."""
    zindex = lay[0]
    n = z.size
    F, b = zindex.shape[0], zindex.shape[1]
    z_new = np.empty(n)
    delta = np.empty(n)
    size = 0.0
    for i in range(n):
        z_new[i] = min(ub[i], max(lb[i], z[i] + step[i]))
        delta[i] = z_new[i] - z[i]
        size = max(size, abs(delta[i]))
    xb = np.empty((F, b))
    Hx = np.empty((F, b))
    for k in range(F):
        for l in range(b):
            xb[k, l] = delta[zindex[k, l]]
    blocks.product(diag, off, lay[4], lay[5], lay[7], xb, Hx)
    value = 0.0
    for k in range(F):
        for l in range(b):
            i = zindex[k, l]
            value += delta[i] * (g[i] + 0.5 * Hx[k, l])
    return z_new, delta, size, value, evaluate.limits_violation(z_new, previous, lb, ub, rate)


@njit
def merit(z, P, S, model, costs, rows, prows, irows, mu, has_rows):
    """``(J, J + mu Σ max(g, 0), max g⁺)`` at z (positions into P)."""
    evaluate.predict(z, model, P, S, np.bool_(False))
    J = evaluate.cost_value(z, P, model, costs)
    if not has_rows:
        return J, J, 0.0
    total, worst = evaluate.row_violation(z, P, model, rows, prows, irows)
    return J, J + mu * total, worst


@njit
def run_loop(z, model, costs, rows, prows, irows, lim, lay, curvature, mu, settings, work, user, radius, max_radius,
             history, counts, incumbent_z, incumbent_J, methods, dual_max, row_capacity, row_nnz, row_width,
             deadline, slack_curvature):
    """The trust-region iteration from a z within the input limits: ``(end state, z, J, merit,
    iterations, radius)``. ``settings = (min_radius, rho0, rho1, rho2, shrink, grow,
    tol_decrease, tol_step, max_iterations)``; ``work = (diag, off, fdiag, foff, rdiag, roff, kdiag,
    koff, g, P, S)``; ``user`` the (empty) user-part addend of :func:`choose_model`. ``history``
    (max_iterations + 1, 7) receives (iteration, merit, predicted,
    actual, radius, step, accepted) rows; ``counts`` (``COUNTS``) the steps per path of
    :func:`~relaxmpc.kernels.chain.step_qp` (6), face solves, interior-point iterations, and the
    models chosen: convexified (or the model asked for), Newton, damped; ``slack_curvature``
    the soft rows' slack curvature ε (the step QP's, :attr:`relaxmpc.qp.StepQP.slack_curvature`
    at the penalty mu).

    End state HANDOVER: the next step needs the Python loop (module docstring); DOMINATED
    (multi-start, with an incumbent solution ``incumbent_z`` of value ``incumbent_J``; ``inf``
    for none): this start cannot end below the incumbent, because an accepted iterate came within
    ``BASIN`` of the incumbent's solution, or the model is accurate at the iterate
    (``|rho - 1| < LOCAL_RATIO``) and J minus twice the predicted decrease is still above it."""
    min_radius, rho0, rho1, rho2, shrink, grow, tol_decrease, tol_step, max_iterations = settings
    diag, off, fdiag, foff, rdiag, roff, kdiag, koff, g, P, S = work
    lb, ub, rate = lim
    previous = model[8]
    n = z.size
    width = previous.size
    has_rows = rows[0].size + prows[3].size + irows[3].size > 0
    z = z.copy()
    J, M, worst = merit(z, P, S, model, costs, rows, prows, irows, mu, has_rows)
    history[0, 0], history[0, 1], history[0, 2], history[0, 3] = 0.0, M, np.nan, np.nan
    history[0, 4], history[0, 5], history[0, 6] = radius, 0.0, 1.0
    act = np.zeros(2 * n, np.int8)
    has_act = np.bool_(False)
    lo, hi, dlo, dhi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    rind = np.zeros(row_capacity + 1, np.int64)
    ridx = np.empty(max(1, row_nnz), np.int64)
    rdat = np.empty(max(1, row_nnz))
    cvals = np.empty(max(1, row_capacity))
    origin = np.empty(max(1, row_capacity), np.int64)
    ract_all = np.zeros(max(1, row_capacity), np.int8)  # the previous QP's active rows, by origin
    gz = np.empty(max(1, row_capacity))  # every row's value at z
    lin = np.empty(max(1, row_capacity))  # ... and its linearization at the step
    select = np.zeros(max(1, row_capacity), np.bool_)
    dP = np.empty_like(P)
    F, b = diag.shape[0], diag.shape[1]
    xb, Hx = np.empty((F, b)), np.empty((F, b))
    Pt = np.empty_like(P)
    timed = deadline < np.inf
    clock = np.zeros(2, np.int64)
    for it in range(1, max_iterations + 1):
        if timed and monotonic(clock) > deadline:
            return TIME_LIMIT, z, J, M, it - 1, radius
        evaluate.predict(z, model, P, S, np.bool_(True))
        evaluate.step_bounds(z, previous, lb, ub, rate, radius, lo, hi, dlo, dhi)
        definite, kind = choose_model(z, P, S, model, costs, lay, lim, curvature, diag, off, g, fdiag, foff, user)
        if not definite:
            return HANDOVER, z, J, M, it - 1, radius
        counts[8 if kind == 2 else (10 if kind == 1 else 9)] += 1  # the model: convexified, Newton, damped
        # the rows by constraint generation: the step QP with the rows active in the previous QP
        # and those violated at z; the rows its solution violates (evaluated without building
        # them, through the predicted displacement) join, until it violates none
        nr = 0
        rounds = 1
        settled = True
        if has_rows:
            evaluate.row_values(z, P, model, rows, prows, irows, gz)
            for r in range(row_capacity):
                select[r] = ract_all[r] != 0 or gz[r] > 0.0
            rounds = GENERATION_ROUNDS
            settled = False
        for _ in range(rounds):
            ru = np.empty(0)
            ract = np.zeros(0, np.int8)
            if has_rows:
                rind[0] = 0
                nr = evaluate.linearize_rows(z, P, S, model, rows, prows, irows, lo, hi, -1.0, rind, ridx, rdat,
                                             cvals, origin, row_width, select)
                ru = np.empty(nr)
                ract = np.zeros(nr, np.int8)
                for r in range(nr):
                    ru[r] = -cvals[r]
                    ract[r] = ract_all[origin[r]]
            path, step, new_act, new_ract, rmult, faces, its = chain.step_qp(
                diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind[:nr + 1], ridx, rdat, ru, act, ract,
                has_act, rdiag, roff, kdiag, koff, methods, dual_max, np.bool_(False), mu if has_rows else np.inf,
                slack_curvature)
            counts[6] += faces
            counts[7] += its
            if path == chain.FAILED or not has_rows:
                settled = True
                break
            evaluate.displacement(step, model, S, dP)
            evaluate.linearized_values(step, dP, P, model, rows, prows, irows, gz, lin)
            grew = False
            for r in range(row_capacity):
                if not select[r] and lin[r] > GENERATION_TOL * max(1.0, abs(gz[r])):
                    select[r] = True
                    grew = True
            if not grew:
                settled = True
                break
            if path != chain.CLOSED_FORM:
                act, has_act = new_act, np.bool_(True)
        if not settled:
            return HANDOVER, z, J, M, it - 1, radius  # the generation did not settle
        if path == chain.FAILED:
            return HANDOVER, z, J, M, it - 1, radius
        counts[path] += 1
        if path == chain.CLOSED_FORM:
            has_act = np.bool_(False)
        else:
            act, has_act = new_act, np.bool_(True)
        if has_rows:
            for r in range(ract_all.size):
                ract_all[r] = 0
            for r in range(nr):
                ract_all[origin[r]] = new_ract[r]
        # trial point: clipped to the bounds (rounding), its model decrease and size
        z_new = np.empty(n)
        size = 0.0
        for i in range(n):
            z_new[i] = min(ub[i], max(lb[i], z[i] + step[i]))
            step[i] = z_new[i] - z[i]
            size = max(size, abs(step[i]))
        if evaluate.limits_violation(z_new, previous, lb, ub, rate) > ROUNDING_TOL:
            return HANDOVER, z, J, M, it - 1, radius
        zindex = lay[0]
        for k in range(F):
            for l in range(b):
                xb[k, l] = step[zindex[k, l]]
        blocks.product(diag, off, lay[4], lay[5], lay[7], xb, Hx)
        model_value = 0.0
        for k in range(F):
            for l in range(b):
                i = zindex[k, l]
                model_value += step[i] * (g[i] + 0.5 * Hx[k, l])
        penalty_now = 0.0
        for r in range(nr):
            row_at = cvals[r]
            lin0 = cvals[r]
            for t in range(rind[r], rind[r + 1]):
                row_at += rdat[t] * step[ridx[t]]
            model_value += mu * max(row_at, 0.0)
            penalty_now += mu * max(lin0, 0.0)
        predicted = penalty_now - model_value
        if converged_rule(tol_decrease, tol_step, True, predicted, size, M):
            history[it, 0], history[it, 1], history[it, 2], history[it, 3] = it, M, predicted, np.nan
            history[it, 4], history[it, 5], history[it, 6] = radius, size, 0.0
            return CONVERGED, z, J, M, it, radius
        J_new, M_new, _ = merit(z_new, Pt, S, model, costs, rows, prows, irows, mu, has_rows)
        actual = M - M_new
        if predicted > 0 and actual >= EXTEND_RATIO * predicted:
            tau = 2.0
            while tau * size <= radius and tau <= EXTEND_MAX:
                z_ext = z + tau * step
                if evaluate.limits_violation(z_ext, previous, lb, ub, rate) > ROUNDING_TOL:
                    break
                J_ext, M_ext, _ = merit(z_ext, Pt, S, model, costs, rows, prows, irows, mu, has_rows)
                if not M_ext < M_new:
                    break
                z_new, J_new, M_new = z_ext, J_ext, M_ext
                tau *= 2.0
            if tau > 2.0:
                size *= tau / 2.0
                actual = M - M_new
        used_radius = radius
        accepted, radius = ratio_rule(rho0, rho1, rho2, shrink, grow, True, predicted, actual, radius, size,
                                      max_radius)
        history[it, 0], history[it, 1], history[it, 2] = it, M_new if accepted else M, predicted
        history[it, 3], history[it, 4], history[it, 5] = actual, used_radius, size
        history[it, 6] = 1.0 if accepted else 0.0
        if accepted:
            z, J, M = z_new, J_new, M_new
            if incumbent_J < np.inf:
                near = True
                for i in range(n):
                    if abs(z[i] - incumbent_z[i]) > BASIN:
                        near = False
                        break
                local = predicted > 0 and abs(actual / predicted - 1.0) < LOCAL_RATIO
                if near or (local and M - 2.0 * predicted > incumbent_J):
                    return DOMINATED, z, J, M, it, radius
        if radius < min_radius:
            return COLLAPSED, z, J, M, it, radius
    return ITERATION_LIMIT, z, J, M, max_iterations, radius


@njit
def project(z0, lim, previous, lay):
    """``(ok, z)``: the Euclidean projection of z0 onto the box and rate limits (``min ||z -
    z0||²``), the step QP with H = I (its own factor) by the chain's methods, clipped to the
    bounds; ok is False when the chain declines or the clipped point leaves the limits by more
    than ``PROJECTION_TOL`` (the caller then projects another way)."""
    lb, ub, rate = lim
    zindex = lay[0]
    F, b = zindex.shape[0], zindex.shape[1]
    m = lay[5].size
    n = z0.size
    width = previous.size
    eye = np.zeros((F, b, b))
    for k in range(F):
        for a in range(b):
            eye[k, a, a] = 1.0
    zero = np.zeros((m, b, b))
    lo, hi, dlo, dhi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        inc = z0[i] - (previous[i] if i < width else z0[i - width])
        lo[i], hi[i] = lb[i] - z0[i], ub[i] - z0[i]
        dlo[i], dhi[i] = -rate[i] - inc, rate[i] - inc
    path, step, _, _, _, _, _ = chain.step_qp(
        eye, zero, eye, zero, lay, np.zeros(n), lo, hi, dlo, dhi, width, np.zeros(1, np.int64), np.zeros(0, np.int64),
        np.zeros(0), np.zeros(0), np.zeros(2 * n, np.int8), np.zeros(0, np.int8), np.bool_(False),
        np.empty((F, b, b)), np.empty((m, b, b)), np.empty((F, b, b)), np.empty((m, b, b)),
        np.int64(chain.USE_ACTIVE_SET | chain.USE_DUAL | chain.USE_INTERIOR), np.int64(chain.DUAL_MAX_VARS),
        np.bool_(False), np.inf, 0.0)
    z = np.empty(n)
    if path == chain.FAILED:
        return False, z
    for i in range(n):
        z[i] = min(ub[i], max(lb[i], z0[i] + step[i]))
    return evaluate.limits_violation(z, previous, lb, ub, rate) <= PROJECTION_TOL, z


@njit
def solve_from(z0, model, costs, rows, prows, irows, lim, lay, curvature, relative_penalty, slack_factor, settings,
               radius, max_radius, incumbent_z, incumbent_J, methods, dual_max, row_capacity, row_nnz, row_width,
               deadline):
    """One whole single-start solve in one compiled call: z0 projected onto the input limits
    when outside them (:func:`project`), the penalty ``mu = relative_penalty max(1, |J(z)|)`` at
    the start, the buffers, :func:`run_loop`, and the end point's row violation. Returns ``(end
    state, z, J, merit, iterations, radius, history, counts, projected, mu, row violation, limits
    violation)`` at the end point;
    end state ``NOT_PROJECTED`` when the projection needs the Python route (nothing else done).
    The soft rows' slack curvature is ``slack_factor max(1, mu)``."""
    kind, Te, hold, applied, p0, theta0, leader, drift, previous, nu = model
    lb, ub, rate = lim
    zindex = lay[0]
    F, b = zindex.shape[0], zindex.shape[1]
    m = lay[5].size
    n = z0.size
    Np = hold.shape[0]
    max_iterations = settings[8]
    history = np.empty((max_iterations + 1, 7))
    counts = np.zeros(COUNTS, np.int64)
    projected = evaluate.limits_violation(z0, previous, lb, ub, rate) > PROJECTION_TOL
    z = z0
    if projected:
        ok, z = project(z0, lim, previous, lay)
        if not ok:
            return NOT_PROJECTED, z0, np.nan, np.nan, 0, radius, history, counts, True, np.nan, np.nan, np.inf
    P = np.empty((Np, F + 1, 2))
    S = np.zeros((Np, F, 2, b) if kind != evaluate.SINGLE_INTEGRATOR else (1, 1, 2, 1))
    evaluate.predict(z, model, P, S, np.bool_(False))
    mu = relative_penalty * max(1.0, abs(evaluate.cost_value(z, P, model, costs)))
    work = (np.zeros((F, b, b)), np.zeros((m, b, b)), np.empty((F, b, b)), np.empty((m, b, b)),
            np.empty((F, b, b)), np.empty((m, b, b)), np.empty((F, b, b)), np.empty((m, b, b)), np.zeros(n), P, S)
    user = (np.zeros((F, b, b)), np.zeros((m, b, b)), np.zeros(n), False)
    end, z, J, M, its, radius = run_loop(z, model, costs, rows, prows, irows, lim, lay, curvature, mu, settings, work,
                                         user, radius, max_radius, history, counts, incumbent_z, incumbent_J,
                                         methods, dual_max, row_capacity, row_nnz, row_width, deadline,
                                         slack_factor * max(1.0, mu))
    worst = 0.0
    if row_capacity > 0:  # (the loop's positions buffer, free again)
        evaluate.predict(z, model, P, S, np.bool_(False))
        worst = evaluate.row_violation(z, P, model, rows, prows, irows)[1]
    return end, z, J, M, its, radius, history, counts, projected, mu, worst, \
        evaluate.limits_violation(z, previous, lb, ub, rate)
