"""The compiled QP methods of the block routes, in one chain: the step QP's solution for a positive
definite H in block storage whose Cholesky factor is at hand.

In order (each tried only when the ones before fail and its bit is in ``methods``):

* CLOSED_FORM: the unconstrained minimizer ``-H⁻¹g`` is feasible;
* ACTIVE_SET: the working set predicted from the previous QP (``has_act``) is optimal after at most
  a few corrections (:mod:`relaxmpc.kernels.activeset`);
* DUAL: up to ``dual_max`` variables, the dual active-set method from the factor in hand
  (:mod:`relaxmpc.kernels.dual`);
* ACTIVE_SET again, from the constraints tight at δ = 0, with more corrections;
* INTERIOR_POLISHED: the interior-point method (:mod:`relaxmpc.kernels.interior`) to a loose
  tolerance, its active set checked exactly as above, or the same at the tight tolerance (up to
  ``INTERIOR_MAX_ROWS`` general rows, which it takes by Woodbury);
* INTERIOR: the tight interior-point solution itself;
* with a finite penalty μ (soft rows) the penalty QP: first, where the previous QP left rows
  violated, the active-set method from that classification (:func:`polish_soft`, ACTIVE_SET);
  else, when the hard QP has no solution the penalty QP shares (infeasible, or a row's multiplier
  above μ), the same from the rows violated at δ = 0 guessed violated (ACTIVE_SET), the dual
  method on its elastic form, slacks as variables (DUAL, up to ``dual_max`` variables and rows),
  and PENALTY: the interior-point method on the soft rows to the tight tolerance, each iterate
  from the loose one on polished to the exact solution its classification points to
  (:func:`relaxmpc.kernels.soft.polish_soft`) until one is;
* FAILED: none of these (the caller solves the QP another way).
"""

from __future__ import annotations

import numpy as np

from . import activeset, blocks, dual, interior
from .jit import njit
from .soft import polish_soft, subset

CLOSED_FORM, ACTIVE_SET, DUAL, INTERIOR_POLISHED, INTERIOR, PENALTY, FAILED = 0, 1, 2, 3, 4, 5, 6
PATHS = ("closed_form", "active_set", "dual", "interior_polished", "interior", "penalty")
USE_ACTIVE_SET, USE_DUAL, USE_INTERIOR = 1, 2, 4
FEASIBILITY_TOL = 1e-12  # the unconstrained minimizer is the QP's solution within this
SMALL_CORRECTIONS = 2  # corrections of a predicted set before the dual method takes over
POLISH_CORRECTIONS = 3
DUAL_MAX_VARS = 64
GENERATION_ROUNDS = 12  # constraint-generation rounds for the general rows
INTERIOR_MAX_ROWS = 128  # general rows the interior-point method takes in the chain ...
INTERIOR_MAX_ROWS_ALONE = 1024  # ... and as the route used alone
PATIENT_CORRECTIONS = 200  # the active-set route alone: corrections while no set repeats ...
ALONE_DUAL_MAX_VARS = 2000  # ... then the dual method (dense: O(n³) to start, a last resort)


@njit
def _interior_takes(methods, nr):
    """Whether the interior-point method is in ``methods`` and takes ``nr`` general rows (by
    Woodbury, a dense matrix of their count: beyond a few hundred a sparse solver does better)."""
    return bool(methods & USE_INTERIOR) and nr <= (INTERIOR_MAX_ROWS_ALONE if methods == USE_INTERIOR
                                                  else INTERIOR_MAX_ROWS)


@njit
def feasible_step(step, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, tol):
    """Whether a step satisfies the QP's bounds, rate rows and general rows (to ``tol``)."""
    n = step.size
    for i in range(n):
        d = step[i] - (step[i - width] if i >= width else 0.0)
        if step[i] > hi[i] + tol or step[i] < lo[i] - tol or d > dhi[i] + tol or d < dlo[i] - tol:
            return False
    for r in range(ru.size):
        if activeset.row_value(r, step, rind, ridx, rdat) > ru[r] + tol * max(1.0, abs(ru[r])):
            return False
    return True


@njit
def factor(diag, off, fdiag, foff, lay):
    """Copy H into fdiag, foff and factor it; whether it is positive definite."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    fdiag[:] = diag
    foff[:] = off
    return blocks.cholesky(fdiag, foff, colptr, rows, slot, np.full(diag.shape[0], diag.shape[1], np.int64),
                           np.bool_(False))


@njit
def step_qp(diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, has_act,
            rdiag, roff, kdiag, koff, methods, dual_max, generate, penalty, eps):
    """``(path, step, act, ract, row multipliers, face solves, interior-point iterations)``
    (see the module docstring); ``generate`` False: every row given is in the QP from the start
    (the caller did the generation); ``penalty`` finite: the rows are soft at that exact penalty,
    their slacks' curvature ``eps`` (the answer is the penalty QP's), infinite: hard.

    General rows enter by constraint generation: the QP is solved with the rows of a working
    subset (those active in the previous QP and those violated at δ = 0), and the rows its
    solution violates join the subset until it violates none. A solution of the QP restricted to
    some rows that satisfies all of them is the QP's solution (it is optimal for a relaxation
    and feasible), so this is exact; rows that never come near active cost one check each."""
    nr = ru.size
    if nr == 0 or not generate:
        return _step_qp(diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract,
                        has_act, rdiag, roff, kdiag, koff, methods, dual_max, penalty, eps)
    keep = np.zeros(nr, np.bool_)
    for r in range(nr):
        keep[r] = ract[r] != 0 or ru[r] < 0.0
    ract = ract.copy()  # updated round by round, the caller's left as it is
    n = g.size
    faces, its = 0, 0
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(g[i]))
    for _ in range(GENERATION_ROUNDS):
        sind, sidx, sdat, su, index = subset(rind, ridx, rdat, ru, keep)
        sact = np.empty(su.size, np.int8)
        for q in range(su.size):
            sact[q] = ract[index[q]]
        path, step, act2, sract, srm, f, i = _step_qp(diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, sind,
                                                      sidx, sdat, su, act, sact, has_act, rdiag, roff, kdiag, koff,
                                                      methods, dual_max, penalty, eps)
        faces += f
        its += i
        if path == FAILED:
            return FAILED, step, act, ract, np.zeros(nr), faces, its
        violated = False
        for r in range(nr):
            if not keep[r] and activeset.row_value(r, step, rind, ridx, rdat) > \
                    ru[r] + activeset.PRIMAL_TOL * scale * max(1.0, abs(ru[r])):
                keep[r] = True
                violated = True
        if not violated:
            ract_out = np.zeros(nr, np.int8)
            rmult = np.zeros(nr)
            for q in range(su.size):
                ract_out[index[q]] = sract[q]
                rmult[index[q]] = srm[q]
            return path, step, act2, ract_out, rmult, faces, its
        # the next round starts from this one's working set and classification of its rows
        act, has_act = act2, np.bool_(path != CLOSED_FORM)
        for q in range(su.size):
            ract[index[q]] = sract[q]
    return FAILED, np.zeros(n), act, ract, np.zeros(nr), faces, its


@njit
def _step_qp(diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, has_act,
             rdiag, roff, kdiag, koff, methods, dual_max, penalty, eps):
    """:func:`step_qp` on all the rows given: the hard methods, then (soft rows) the penalty QP."""
    nr = ru.size
    soft = penalty < np.inf and nr > 0
    faces = 0
    predicted_violated = False
    if soft and has_act:
        for r in range(nr):
            if ract[r] == interior.VIOLATED:
                predicted_violated = True
                break
    if predicted_violated and methods & USE_ACTIVE_SET:
        # rows violated in the previous QP: the penalty QP from that classification first
        ok, step2, act3, ract3, rm3, f = _predicted_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat,
                                                         ru, act, ract, rdiag, roff, penalty, eps)
        faces += f
        if ok:
            return ACTIVE_SET, step2, act3, ract3, rm3, faces, 0
    if predicted_violated and methods & USE_DUAL and g.size + nr <= dual_max:
        path, step, act2, ract2, rmult, its = FAILED, np.zeros(g.size), act, ract, np.zeros(nr), 0
    else:
        path, step, act2, ract2, rmult, f, its = _hard_step_qp(
            diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, has_act, rdiag,
            roff, kdiag, koff, methods, dual_max, not soft)
        faces += f
    if not soft:
        return path, step, act2, ract2, rmult, faces, its
    if path != FAILED and path != INTERIOR:
        shared = True
        for r in range(nr):
            if rmult[r] > penalty * (1.0 + 1e-9):
                shared = False
                break
        if shared:  # the hard QP's solution is the penalty QP's
            return path, step, act2, ract2, rmult, faces, its
    if methods & USE_ACTIVE_SET and not predicted_violated:
        # the rows violated at δ = 0 guessed violated at the solution, the bounds as predicted
        guess = np.zeros(nr, np.int8)
        for r in range(nr):
            if ru[r] < 0.0:
                guess[r] = interior.VIOLATED
        start = act if has_act else activeset.predict_active(np.zeros(g.size), lo, hi, dlo, dhi, width, rind, ridx,
                                                             rdat, ru, np.zeros(nr, np.int8))
        ok, step2, act3, ract3, rm3, f = _predicted_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat,
                                                         ru, start, guess, rdiag, roff, penalty, eps)
        faces += f
        if ok:
            return ACTIVE_SET, step2, act3, ract3, rm3, faces, its
    if methods & USE_DUAL and g.size + nr <= dual_max:
        ok, step2, act3, ract3, rm3 = _elastic_dual(fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat,
                                                     ru, penalty, eps)
        if ok:
            return DUAL, step2, act3, ract3, rm3, faces, its
    if not _interior_takes(methods, nr):
        return FAILED, step, act, ract, rmult, faces, its
    # one run to the tight tolerance, every iterate from the loose one on polished until one is exact
    status, xi, guess, rguess, more, rm3, f = interior.solve_qp(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx,
                                                                rdat, ru, kdiag, koff, interior.TIGHT,
                                                                np.int64(interior.MAX_ITERATIONS), penalty, eps, rdiag,
                                                                roff, np.bool_(True))
    its += more
    faces += f
    if status == interior.POLISHED:
        return PENALTY, xi, guess, rguess, rm3, faces, its
    return FAILED, step, act, ract, rmult, faces, its


@njit
def _predicted_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, rdiag, roff, penalty,
                    eps):
    """:func:`polish_soft` from a predicted classification (the previous QP's, or a guess), its
    violated rows' cost first linearized at δ = 0."""
    return polish_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, rdiag, roff,
                       penalty, eps, np.zeros(g.size))


@njit
def _elastic_dual(fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, penalty, eps):
    """The penalty QP solved exactly by the dual method in its elastic form: the variables
    ``(δ, t)``, the rows ``Cδ - t <= u``, ``t >= 0``, the cost ``gᵀδ + ½ δᵀHδ + Σ (μ t + ½ ε t²)``
    (H = L Lᵀ from the factor in hand, the slacks' block ``√ε I``). ``(ok, δ, act, ract, row
    multipliers)``: ract 1 for a row active with t = 0, ``interior.VIOLATED`` for t > 0."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    n = g.size
    nr = ru.size
    F, b = zindex.shape[0], zindex.shape[1]
    na = n + nr
    L = np.zeros((na, na))
    for k in range(F):
        for a in range(b):
            for c in range(a + 1):
                L[k * b + a, k * b + c] = fdiag[k, a, c]
        for s_ in range(colptr[k], colptr[k + 1]):
            i = rows[s_]
            for a in range(b):
                for c in range(b):
                    L[i * b + a, k * b + c] = foff[s_, a, c]
    root = np.sqrt(eps)
    at = np.empty(na, np.int64)
    gs = np.empty(na)
    for k in range(F):
        for l in range(b):
            at[zindex[k, l]] = k * b + l
            gs[k * b + l] = g[zindex[k, l]]
    lo2, hi2 = np.empty(na), np.empty(na)
    dlo2, dhi2 = np.full(na, -np.inf), np.full(na, np.inf)
    lo2[:n], hi2[:n], dlo2[:n], dhi2[:n] = lo, hi, dlo, dhi
    for q in range(nr):
        L[n + q, n + q] = root
        at[n + q] = n + q
        gs[n + q] = penalty
        lo2[n + q], hi2[n + q] = 0.0, np.inf
    nnz = rind[nr]
    rind2 = np.empty(nr + 1, np.int64)
    ridx2 = np.empty(nnz + nr, np.int64)
    rdat2 = np.empty(nnz + nr)
    t = 0
    for q in range(nr):
        rind2[q] = t
        for k in range(rind[q], rind[q + 1]):
            ridx2[t], rdat2[t] = ridx[k], rdat[k]
            t += 1
        ridx2[t], rdat2[t] = n + q, -1.0
        t += 1
    rind2[nr] = t
    if root <= 0.0:
        return False, np.zeros(n), np.zeros(2 * n, np.int8), np.zeros(nr, np.int8), np.zeros(nr)
    ok, x, flags, mult = dual.solve_dense(L, gs, lo2, hi2, dlo2, dhi2, width, at, rind2, ridx2, rdat2, ru)
    act = np.zeros(2 * n, np.int8)
    ract = np.zeros(nr, np.int8)
    rmult = np.zeros(nr)
    if not ok:
        return False, x[:n].copy(), act, ract, rmult
    for i in range(n):
        act[i] = 1 if flags[na + i] else (-1 if flags[i] else 0)
        act[n + i] = 1 if flags[3 * na + i] else (-1 if flags[2 * na + i] else 0)
    for q in range(nr):
        rmult[q] = mult[4 * na + q]
        if x[n + q] > 0.0 and not flags[n + q]:
            ract[q] = interior.VIOLATED
        elif flags[4 * na + q]:
            ract[q] = 1
    return True, x[:n].copy(), act, ract, rmult


@njit
def _hard_step_qp(diag, off, fdiag, foff, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, has_act,
                  rdiag, roff, kdiag, koff, methods, dual_max, with_interior):
    """The hard rows' methods of :func:`step_qp` (the interior-point method if ``with_interior``)."""
    zindex, block_of, local_of, position, colptr, rows, slot, structural = lay
    n = g.size
    nr = ru.size
    F, b = zindex.shape[0], zindex.shape[1]
    full = np.full(F, b, np.int64)
    x = np.empty((F, b))
    for k in range(F):
        for l in range(b):
            x[k, l] = -g[zindex[k, l]]
    blocks.solve(fdiag, foff, colptr, rows, full, x)
    step = np.empty(n)
    for k in range(F):
        for l in range(b):
            step[zindex[k, l]] = x[k, l]
    rmult = np.zeros(nr)
    if feasible_step(step, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, FEASIBILITY_TOL):
        return CLOSED_FORM, step, act, ract, rmult, 0, 0
    faces = 0
    alone = methods == USE_ACTIVE_SET  # nothing to hand over to: correct patiently
    patient = np.bool_(alone)
    if methods & USE_ACTIVE_SET and has_act:  # a right prediction costs one face solve
        ok, step2, act2, ract2, rm2, more = activeset.solve_predicted(
            diag, off, lay, g, lo, hi, dlo, dhi, act, width, rind, ridx, rdat, ru, ract, rdiag, roff,
            np.int64(SMALL_CORRECTIONS if methods & USE_DUAL and n <= dual_max else activeset.CORRECTIONS), patient)
        faces += more
        if ok:
            return ACTIVE_SET, step2, act2, ract2, rm2, faces, 0
    # the dual method: in the chain for small QPs; for the active-set route used alone, as the
    # finite method that takes over where primal-dual corrections cycle (after them, below)
    for use_dual in range(2):
        if use_dual == 0 and not (methods & USE_DUAL and n <= dual_max):
            continue
        if use_dual == 1:
            if not alone or n > ALONE_DUAL_MAX_VARS:
                break
            ract0 = np.zeros(nr, np.int8)
            act0 = activeset.predict_active(np.zeros(n), lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, ract0)
            ok, step2, act2, ract2, rm2, more = activeset.solve_predicted(
                diag, off, lay, g, lo, hi, dlo, dhi, act0, width, rind, ridx, rdat, ru, ract0, rdiag, roff,
                np.int64(max(activeset.CORRECTIONS, min(PATIENT_CORRECTIONS, 2 * (n + nr)))), patient)
            faces += more
            if ok:
                return ACTIVE_SET, step2, act2, ract2, rm2, faces, 0
        L = np.zeros((n, n))  # the factor in elimination order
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
        ok, step2, flags, mult = dual.solve_dense(L, gs, lo, hi, dlo, dhi, width, at, rind, ridx, rdat, ru)
        if ok:
            act2 = np.zeros(2 * n, np.int8)
            ract2 = np.zeros(nr, np.int8)
            for i in range(n):
                act2[i] = 1 if flags[n + i] else (-1 if flags[i] else 0)
                act2[n + i] = 1 if flags[3 * n + i] else (-1 if flags[2 * n + i] else 0)
            for q in range(nr):
                ract2[q] = flags[4 * n + q]
                rmult[q] = mult[4 * n + q]
            return DUAL, step2, act2, ract2, rmult, faces, 0
    if methods & USE_ACTIVE_SET and not alone:
        ract0 = np.zeros(nr, np.int8)
        act0 = activeset.predict_active(np.zeros(n), lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, ract0)
        ok, step2, act2, ract2, rm2, more = activeset.solve_predicted(
            diag, off, lay, g, lo, hi, dlo, dhi, act0, width, rind, ridx, rdat, ru, ract0, rdiag, roff,
            np.int64(max(activeset.CORRECTIONS, min(PATIENT_CORRECTIONS, 2 * (n + nr))) if alone
                     else activeset.CORRECTIONS), patient)
        faces += more
        if ok:
            return ACTIVE_SET, step2, act2, ract2, rm2, faces, 0
    iterations = 0
    if with_interior and _interior_takes(methods, nr):
        for tol in (interior.LOOSE, interior.TIGHT):
            status, xi, guess, rguess, its, _, _ = interior.solve_qp(diag, off, lay, g, lo, hi, dlo, dhi, width,
                                                                     rind, ridx, rdat, ru, kdiag, koff, tol,
                                                                     np.int64(interior.MAX_ITERATIONS), np.inf, 0.0,
                                                                     rdiag, roff, np.bool_(False))
            iterations += its
            if status != 1 and status != 2:
                continue
            ok, step2, act2, ract2, rm2, more = activeset.solve_predicted(
                diag, off, lay, g, lo, hi, dlo, dhi, guess, width, rind, ridx, rdat, ru, rguess, rdiag, roff,
                np.int64(POLISH_CORRECTIONS), np.bool_(False))
            faces += more
            if ok:
                return INTERIOR_POLISHED, step2, act2, ract2, rm2, faces, iterations
            if tol == interior.TIGHT:
                ract3 = np.zeros(nr, np.int8)
                act3 = activeset.predict_active(xi, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, ract3)
                return INTERIOR, xi, act3, ract3, rmult, faces, iterations
    return FAILED, step, act, ract, rmult, faces, iterations
