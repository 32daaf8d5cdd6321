"""The certificate rule of a conic lower bound, as a helper for any relaxation written in CVXPY.

A relaxation's ``lower_bound`` is what its solver proves, not what it prints: the *dual* objective
of the conic problem (plus the constants CVXPY keeps outside it), called certified only when
Clarabel converged with primal and dual residuals at most :data:`CERTIFY_RESIDUAL` and a relative
duality gap at most :data:`CERTIFY_TOL`. The built-in Shor relaxations use this rule; a user
relaxation calls :func:`conic_dual_bound` on its own CVXPY problem and returns a
:class:`~relaxmpc.BoundResult` from what it gives (see the extending guide).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

CERTIFY_TOL = 1e-7  # relative duality gap required to call a bound certified
CERTIFY_RESIDUAL = 1e-8  # primal and dual residuals required
CLARABEL_OPTIONS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 400}


@dataclass(frozen=True)
class DualBound:
    """What a conic solve proves about a minimization.

    Attributes
    ----------
    lower_bound : float
        The dual objective (``-inf`` when the solve gave none): a valid lower bound on the
        problem's minimum when ``certified``.
    certified : bool
        Whether the solve met the certificate rule (module docstring).
    primal : float
        The primal objective CVXPY reports.
    accuracy : dict
        ``primal_residual``, ``dual_residual``, ``gap`` (relative) and ``solver_status``.
    """

    lower_bound: float
    certified: bool
    primal: float
    accuracy: dict = field(default_factory=dict)


def conic_dual_bound(prob, options: dict | None = None) -> DualBound:
    """Solve the CVXPY minimization ``prob`` with Clarabel and read its certified lower bound.

    The problem is solved through its problem data so that Clarabel's own solution (dual
    objective, residuals) is kept; the variable values are then handed back to CVXPY, so that the
    caller can read a candidate from them. Clarabel's "AlmostSolved" with small residuals counts:
    the accuracy is judged from the residuals and the gap, not from the status flag (a dual
    residual ε moves the bound by at most about ε times the size of the variables)."""
    import cvxpy as cp

    data, chain, inverse = prob.get_problem_data(cp.CLARABEL)
    settings = {**CLARABEL_OPTIONS, **(options or {})}
    raw = chain.solve_via_data(prob, data, False, False, settings)
    inverse[-1].solver_options = settings
    with warnings.catch_warnings():  # accuracy is judged below from the residuals
        warnings.simplefilter("ignore")
        prob.unpack_results(raw, chain, inverse)
    primal = float(prob.value) if prob.value is not None else np.nan
    offset = primal - float(raw.obj_val)  # constants CVXPY keeps outside the conic problem
    dual = float(raw.obj_val_dual) + offset
    accuracy = {"primal_residual": float(raw.r_prim), "dual_residual": float(raw.r_dual),
                "gap": abs(primal - dual) / max(1.0, abs(primal)), "solver_status": str(raw.status)}
    certified = bool(accuracy["solver_status"] in ("Solved", "AlmostSolved")
                     and accuracy["primal_residual"] <= CERTIFY_RESIDUAL
                     and accuracy["dual_residual"] <= CERTIFY_RESIDUAL and accuracy["gap"] <= CERTIFY_TOL
                     and np.isfinite(dual))
    return DualBound(dual if np.isfinite(dual) else -np.inf, certified, primal, accuracy)
