"""A user method as a plug-in: SciPy's trust-constr on the problem's own objective and gradient.

Load it with ``relaxmpc compare --plugin examples/plugins/trust_constr.py --methods trust-constr,...``
(or ``import`` it from Python). It declares what it honours: box input limits and nothing else.
"""

from dataclasses import dataclass

import numpy as np
from scipy.optimize import LinearConstraint, minimize

import relaxmpc as rm


@dataclass(frozen=True)
class TrustConstrSettings:
    max_iterations: int = 500
    gtol: float = 1e-8


def solve_trust_constr(problem, request):
    """Minimize J over the box and rate limits with ``scipy.optimize.minimize(method="trust-constr")``."""
    lower, upper, rate = problem.input_limits.tiled(problem)
    D, d0 = problem.increment_matrix, problem.increment_offset
    rates = LinearConstraint(D, d0 - rate, d0 + rate)  # -rate <= D z - d0 <= rate
    out = minimize(problem.objective, request.initial_guess, jac=lambda z: np.ravel(problem.gradient(z)),
                   method="trust-constr", bounds=list(zip(lower, upper)), constraints=[rates],
                   options={"maxiter": request.settings.max_iterations, "gtol": request.settings.gtol})
    status = "optimal" if out.status in (1, 2) else "max_iterations"
    z = problem.repair(out.x)  # interior points stop a hair outside active bounds
    return rm.SolveResult.from_inputs(problem, z, status=status, iterations=out.nit, solver="scipy-trust-constr",
                                      message=str(out.message))


rm.register_method("trust-constr", solve_trust_constr, TrustConstrSettings,
                   rm.Capabilities(constraints={"input-limits"}, input_sets={"box"}),
                   "SciPy trust-constr (a user plug-in)", replace=True)
