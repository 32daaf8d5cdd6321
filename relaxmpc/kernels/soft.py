"""The penalty QP's exact solution from a classification of its soft rows (violated, active,
inactive): the violated rows' cost enters the gradient, the others stay hard rows of a QP the
active-set method solves from a predicted working set, and a row breaking the penalty QP's
optimality conditions changes class. Used by the chain from a predicted classification and by
the interior-point method from its iterates' (:func:`relaxmpc.kernels.interior.solve_qp`)."""

from __future__ import annotations

import numpy as np

from . import activeset
from .jit import njit

VIOLATED = 2  # ract of a soft row whose slack is positive at the solution (1: active, 0: inactive)
SOFT_ROUNDS = 6  # classification changes and re-linearizations of the penalty QP's polish


@njit
def subset(rind, ridx, rdat, ru, keep):
    """The rows marked in ``keep`` as their own CSR, and their indices."""
    nr = ru.size
    count, nnz = 0, 0
    for r in range(nr):
        if keep[r]:
            count += 1
            nnz += rind[r + 1] - rind[r]
    sind = np.zeros(count + 1, np.int64)
    sidx = np.empty(nnz, np.int64)
    sdat = np.empty(nnz)
    su = np.empty(count)
    index = np.empty(count, np.int64)
    q, t = 0, 0
    for r in range(nr):
        if not keep[r]:
            continue
        for s in range(rind[r], rind[r + 1]):
            sidx[t] = ridx[s]
            sdat[t] = rdat[s]
            t += 1
        sind[q + 1] = t
        su[q] = ru[r]
        index[q] = r
        q += 1
    return sind, sidx, sdat, su, index


@njit
def polish_soft(diag, off, lay, g, lo, hi, dlo, dhi, width, rind, ridx, rdat, ru, act, ract, rdiag, roff, penalty, eps,
                x):
    """The penalty QP's exact solution from a classification of its soft rows (``ract``: 0
    inactive, 1 active, ``VIOLATED``; an interior-point point's or the previous QP's)
    near ``x``: the violated rows' cost ``μ r + ½ ε r²`` enters the gradient linearly at x's
    violation, the others stay hard rows of a QP solved from the predicted working set. The
    penalty QP's optimality conditions are that the hard rows' multipliers are at most μ and the
    violated rows are not satisfied strictly; a row breaking them changes class (active to
    violated, violated to active) and the QP is solved again, as is a step whose linearization
    point moved (until ε times the move is at rounding level), at most ``SOFT_ROUNDS`` times.
    ``(ok, step, act, ract, row multipliers, face solves)``; ract marks the violated rows
    ``VIOLATED``."""
    n = g.size
    nr = ru.size
    ract = ract.copy()
    x = x.copy()
    faces = 0
    for _ in range(SOFT_ROUNDS):
        keep = np.empty(nr, np.bool_)
        g2 = g.copy()
        for r in range(nr):
            keep[r] = ract[r] != VIOLATED
            if not keep[r]:
                excess = max(0.0, activeset.row_value(r, x, rind, ridx, rdat) - ru[r])
                coef = penalty + eps * excess
                for t in range(rind[r], rind[r + 1]):
                    g2[ridx[t]] += coef * rdat[t]
        sind, sidx, sdat, su, index = subset(rind, ridx, rdat, ru, keep)
        sract = np.empty(su.size, np.int8)
        for q in range(su.size):
            sract[q] = ract[index[q]]
        # the active-set method's tolerances are relative to the gradient, which the violated
        # rows' μ can inflate by orders of magnitude: the objective is scaled back to g's size
        # (the same solution, the multipliers scaled by the same factor)
        grow = 1.0
        for i in range(n):
            grow = max(grow, abs(g2[i]))
        base = 1.0
        for i in range(n):
            base = max(base, abs(g[i]))
        grow /= base
        if grow > 1.0:
            ok, step, act2, sract2, srm, f = activeset.solve_predicted(
                diag / grow, off / grow, lay, g2 / grow, lo, hi, dlo, dhi, act, width, sind, sidx, sdat, su, sract,
                rdiag, roff, np.int64(activeset.CORRECTIONS), np.bool_(False))
            srm *= grow
        else:
            ok, step, act2, sract2, srm, f = activeset.solve_predicted(
                diag, off, lay, g2, lo, hi, dlo, dhi, act, width, sind, sidx, sdat, su, sract, rdiag, roff,
                np.int64(activeset.CORRECTIONS), np.bool_(False))
        faces += f
        if not ok:
            return False, step, act2, np.zeros(nr, np.int8), np.zeros(nr), faces
        scale = 1.0
        for i in range(n):
            scale = max(scale, abs(g2[i]))
        changed = False
        rmult = np.zeros(nr)
        for q in range(su.size):
            r = index[q]
            if srm[q] > penalty * (1.0 + 1e-9):  # the row is worth more than its penalty: violated
                ract[r] = VIOLATED
                changed = True
            else:
                ract[r] = sract2[q]
                rmult[r] = srm[q]
        for r in range(nr):
            if not keep[r]:
                if activeset.row_value(r, step, rind, ridx, rdat) < ru[r] - activeset.PRIMAL_TOL * scale * \
                        max(1.0, abs(ru[r])):  # satisfied strictly: its slack is zero, the row active
                    ract[r] = 1
                    changed = True
                else:
                    rmult[r] = penalty
        moved = 0.0
        size = 1.0
        for i in range(n):
            moved = max(moved, abs(step[i] - x[i]))
            size = max(size, abs(step[i]))
        x = step
        act = act2
        if not changed and moved * eps <= 1e-14 * size * max(1.0, penalty):
            return True, step, act2, ract, rmult, faces
    return False, x, act, np.zeros(nr, np.int8), np.zeros(nr), faces
