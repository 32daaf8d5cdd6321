"""Registry of solution methods: ``solve(problem, method, backend, **options)`` dispatches here.

Each method is a function ``(problem, backend, settings) -> SolveResult`` with its own
settings dataclass; methods whose optional packages are missing are simply not registered.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import InvalidInputError, SolverNotFoundError
from ..problems import CentroidMPC, DistanceMPC, MPCProblem
from .qp import QPSettings, solve_qp
from .result import SolveResult
from .scp import (
    ConvexifiedSCPSettings,
    GaussNewtonSCPSettings,
    LocalSCPSettings,
    MultiStartSCPSettings,
    NewtonSCPSettings,
    SCPSettings,
    solve_scp,
    solve_scp_convexified,
    solve_scp_gauss_newton,
    solve_scp_local,
    solve_scp_multistart,
    solve_scp_newton,
)
from .slsqp import SLSQPSettings, solve_slsqp


@dataclass(frozen=True)
class Method:
    name: str
    function: Callable[..., SolveResult]
    settings: type
    kinds: tuple[str, ...]
    description: str


METHODS: dict[str, Method] = {}


def register(method: Method) -> None:
    METHODS[method.name] = method


register(Method("scp", solve_scp, SCPSettings, ("distance", "centroid"),
                "trust-region sequential convex programming (Newton QPs, convexified where indefinite)"))
register(Method("scp-gn", solve_scp_gauss_newton, GaussNewtonSCPSettings, ("distance", "centroid"),
                "scp on the Gauss-Newton model alone (squared distances linearized)"))
register(Method("scp-local", solve_scp_local, LocalSCPSettings, ("distance", "centroid"),
                "scp from the given start alone (the closed loop's warm-started solve)"))
register(Method("scp-convex", solve_scp_convexified, ConvexifiedSCPSettings, ("distance",),
                "SCP with Gauss-Newton plus the PSD part of the exact Hessian (convexified SQP)"))
register(Method("scp-newton", solve_scp_newton, NewtonSCPSettings, ("distance",),
                "scp's default model by name: the exact Hessian, convexified where indefinite"))
register(Method("scp-multistart", solve_scp_multistart, MultiStartSCPSettings, ("distance",),
                "SCP from the given start, zero, the held inputs and seeded random starts; the best"))
register(Method("qp", solve_qp, QPSettings, ("centroid",), "the centroid MPC as one exact QP"))
register(Method("slsqp", solve_slsqp, SLSQPSettings, ("distance", "centroid"),
                "SciPy SLSQP with exact gradients"))


try:  # optional: the IPOPT reference needs CasADi (the "ipopt" extra)
    import casadi  # noqa: F401
except ImportError:  # pragma: no cover
    pass
else:
    from .ipopt import FatropSettings, IpoptSettings, solve_fatrop, solve_ipopt

    register(Method("ipopt", solve_ipopt, IpoptSettings, ("distance", "centroid"),
                    "CasADi + IPOPT, exact Hessian (reference); starts='best' for the best-known mode"))
    register(Method("fatrop", solve_fatrop, FatropSettings, ("distance", "centroid"),
                    "CasADi + FATROP (general NLP structure)"))


from ..relaxations import RelaxedSCPSettings, solve_scp_relaxed  # noqa: E402 (needs the registry above)

register(Method("scp-relaxed", solve_scp_relaxed, RelaxedSCPSettings, ("distance",),
                "SCP started from the candidate of a convex relaxation (shor-rlt by default)"))


@functools.cache
def _field_names(settings_class: type) -> frozenset:
    return frozenset(f.name for f in dataclasses.fields(settings_class))


def default_method(problem: MPCProblem) -> str:
    return "scp" if isinstance(problem, DistanceMPC) else "qp"


def solve(problem: MPCProblem, method: str | None = None, backend: str | None = None,
          workspace: dict | None = None, **options: Any) -> SolveResult:
    """Solve an MPC problem.

    Parameters
    ----------
    problem : a :class:`DistanceMPC` or :class:`CentroidMPC`.
    method : a registered method name; default ``"scp"`` for distance, ``"qp"`` for centroid.
    backend : the QP route (e.g. ``"cvxpy-clarabel"``); default the fastest available.
    workspace : optional dict holding this caller's compiled QPs (default: a process-wide
        cache); the simulator gives each run its own so that runs are reproducible.
    options : fields of the method's settings dataclass, plus ``initial_guess`` for
        iterative methods (default: the instance's, else the previous inputs held).
    """
    if not isinstance(problem, (DistanceMPC, CentroidMPC)):
        raise InvalidInputError("problem", f"expected a DistanceMPC or CentroidMPC, got {type(problem).__name__}")
    name = method or default_method(problem)
    if name not in METHODS:
        raise SolverNotFoundError(f"unknown method {name!r}; available: {', '.join(sorted(METHODS))}")
    entry = METHODS[name]
    if problem.kind not in entry.kinds:
        raise InvalidInputError("method", f"{name!r} does not solve {problem.kind} problems")
    extra = {}
    if "initial_guess" in options:
        extra["initial_guess"] = options.pop("initial_guess")
    fields = _field_names(entry.settings)
    unknown = set(options) - fields
    if unknown:
        raise InvalidInputError(
            "options", f"unknown option(s) {sorted(unknown)} for method {name!r}; known: {sorted(fields)}"
        )
    return entry.function(problem, backend=backend, settings=entry.settings(**options),
                          workspace=workspace, **extra)
