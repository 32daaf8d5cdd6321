"""Solution methods: the registry :data:`~relaxmpc.METHODS` and :func:`~relaxmpc.solve`, which checks that the method
can honour the problem, runs it and makes its result the truth about that problem.

A method is a function ``function(problem, request) -> SolveResult`` (``request`` a
:class:`~relaxmpc.SolveRequest`: validated settings, start, QP route, workspace, deadline), registered
with :func:`~relaxmpc.register_method` together with its settings dataclass and its
:class:`~relaxmpc.modelling.capabilities.Capabilities`. Methods whose optional packages are missing are not
registered.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InvalidInputError, RelaxmpcError, SolverError, UnsupportedProblemError
from ..modelling.capabilities import ANY, Capabilities
from ..modelling.problems import MPCProblem, as_problem
from ..qp import ROUTES, default_route
from ..registry import Registry
from . import memory
from .result import FEASIBILITY_TOL, STATUSES, SolveResult


@dataclass(frozen=True)
class Method:
    """A registered method.

    Attributes
    ----------
    name : str
    function : callable
        ``function(problem, request) -> SolveResult``.
    settings : type or None
        A dataclass whose fields are the method's options (validated in its ``__post_init__``).
    capabilities : Capabilities
        What it can honour; :func:`~relaxmpc.solve` refuses the rest.
    description : str
    preset : dict
        Defaults that override the settings class's own (e.g. ``scp-gn`` is ``scp`` with
        ``model="gauss-newton"``).
    uses_backend : bool
        Whether ``backend=`` (a QP route) applies.
    memory : str
        Its memory model (:mod:`relaxmpc.solvers.memory`): ``"structured"``, ``"nlp"``,
        ``"dense"``, ``"cvxpy"``, or ``"data"`` (the problem's data alone; a user method's default).
    """

    name: str
    function: Callable[..., SolveResult]
    settings: type | None = None
    capabilities: Capabilities = ANY
    description: str = ""
    preset: dict = field(default_factory=dict)
    uses_backend: bool = False
    memory: str = "data"

    def make_settings(self, options: dict):
        """The method's settings from keyword options (cached per option set); an unknown option is an
        error naming it.
        """
        try:
            key = (self.name, id(self.settings), tuple(sorted(options.items())))
            hash(key)
        except TypeError:
            return self._make_settings(options)
        cached = _SETTINGS.get(key)
        if cached is None:
            cached = self._make_settings(options)
            if len(_SETTINGS) > 512:
                _SETTINGS.clear()
            _SETTINGS[key] = cached
        return cached

    def _make_settings(self, options: dict):
        if self.settings is None:
            if options:
                raise InvalidInputError("options", f"method {self.name!r} takes no options, got {sorted(options)}")
            return None
        known = {f.name for f in dataclasses.fields(self.settings)}
        unknown = set(options) - known
        if "time_limit" in unknown:
            timed = sorted(m.name for m in METHODS.values() if m.settings is not None
                           and "time_limit" in {f.name for f in dataclasses.fields(m.settings)})
            why = getattr(self.settings, "no_time_limit", "its settings have none")
            raise InvalidInputError("options.time_limit", f"method {self.name!r} cannot honour a time limit ({why}); "
                                                          f"methods that can: {', '.join(timed)}")
        if unknown:
            raise InvalidInputError("options", f"unknown option(s) {sorted(unknown)} for method {self.name!r}; "
                                               f"known: {sorted(known)}")
        try:
            return self.settings(**{**self.preset, **options})
        except RelaxmpcError:
            raise
        except (TypeError, ValueError) as exc:
            raise InvalidInputError("options", f"bad option for method {self.name!r}: {exc}") from None


_SETTINGS: dict = {}  # validated settings by (method, options): building them is not free
_SUPPORTED: dict = {}  # capability checks by (capabilities, problem class, problem structure)


@dataclass
class SolveRequest:
    """What :func:`~relaxmpc.solve` hands a method besides the problem.

    Attributes
    ----------
    settings : dataclass or None
        The method's settings (None if it has none).
    initial_guess : array, shape (n_vars,)
        The validated start (the problem's default guess unless given).
    backend : str or None
        The QP route name, or None for the method's default.
    workspace : dict or None
        Where the method keeps solvers set up for this caller (the closed loop gives each run
        its own, so that runs are reproducible).
    deadline : float
        The ``time.perf_counter()`` value past which the method should stop (status
        ``time_limit``); ``inf`` when there is no limit.
    method : str
        The registered name the method was called by.
    """

    settings: Any
    initial_guess: np.ndarray
    backend: str | None
    workspace: dict | None
    deadline: float = math.inf
    method: str = ""


METHODS: Registry[Method] = Registry("method")
"""Registered methods by name."""


def register_method(name: str, function: Callable, settings: type | None = None,
                    capabilities: Capabilities = ANY, description: str = "", preset: dict | None = None,
                    uses_backend: bool = False, replace: bool = False, memory: str = "data") -> Method:
    """Register a method (see the module docstring); returns its :class:`~relaxmpc.Method` entry.

    Examples
    --------
    >>> import numpy as np, relaxmpc as rm
    >>> def hold_previous(problem, request):
    ...     U = np.repeat(problem.previous_inputs[1:][None], problem.control_horizon, axis=0)
    ...     return rm.SolveResult.from_inputs(problem, U, status="optimal")
    >>> entry = rm.register_method("hold-previous", hold_previous, replace=True)
    """
    from .memory import FAMILIES

    if memory not in FAMILIES:
        raise InvalidInputError("memory", f"unknown memory model {memory!r}; available: {', '.join(FAMILIES)}")
    entry = Method(name, function, settings, capabilities, description, dict(preset or {}), uses_backend, memory)
    METHODS.register(name, entry, replace=replace)
    return entry


def register(method: Method, replace: bool = False) -> Method:
    """Register a prepared :class:`~relaxmpc.Method` entry."""
    METHODS.register(method.name, method, replace=replace)
    return method


def default_method(problem: MPCProblem) -> str:
    """``"qp"`` for convex problems, else ``"scp"``."""
    return "qp" if problem.is_quadratic() else "scp"


def resolve(method: str | Callable | None, problem: MPCProblem) -> Method:
    """The :class:`~relaxmpc.Method` for a name, a callable or None (the default for the problem)."""
    if method is None:
        return METHODS[default_method(problem)]
    if callable(method) and not isinstance(method, str):
        return Method(getattr(method, "__name__", "callable"), method)
    if not isinstance(method, str):
        raise InvalidInputError("method", f"must be a method name or a callable, got {type(method).__name__}")
    return METHODS[method]


def check_method(entry: Method, problem: MPCProblem, backend: str | None = None) -> None:
    """Raise :class:`~relaxmpc.errors.UnsupportedProblemError` if ``entry`` (with ``backend``) cannot
    honour ``problem``."""
    key = (id(entry.capabilities), type(problem), problem.shape_key())
    parts = _SUPPORTED.get(key)
    if parts is None:
        parts = entry.capabilities.unsupported(problem)
        if len(_SUPPORTED) > 4096:
            _SUPPORTED.clear()
        _SUPPORTED[key] = parts
    parts = list(parts)
    if backend is not None:
        if not entry.uses_backend:
            raise InvalidInputError("backend", f"method {entry.name!r} does not use a QP route")
        parts += ROUTES[backend].unsupported(problem.input_set == "norm", problem.n_vars,
                                             cost_rows=bool(problem.nonsmooth_terms()))
    if parts:
        raise UnsupportedProblemError(entry.name, parts)


def solve(problem: MPCProblem, method: str | Callable | None = None, backend: str | None = None,
          workspace: dict | None = None, **options: Any) -> SolveResult:
    """Solve an MPC problem.

    Parameters
    ----------
    problem : MPCProblem
        Any problem built from terms (:class:`~relaxmpc.modelling.problems.DistanceMPC`,
        :class:`~relaxmpc.modelling.problems.CentroidMPC`, ...).
    method : str or callable, optional
        A registered method name (:data:`~relaxmpc.METHODS`) or a function ``(problem, request) ->
        SolveResult``; default ``"qp"`` for convex problems, ``"scp"`` otherwise.
    backend : str, optional
        The QP route (``relaxmpc.qp.ROUTES``), for methods that use one; default the fastest
        that supports the problem.
    workspace : dict, optional
        Where compiled QPs live for this caller (default: a process-wide cache).
    **options
        Fields of the method's settings dataclass, plus ``initial_guess`` (default: the
        problem's, else the previous inputs held).

    Returns
    -------
    SolveResult
        Its ``objective`` is the problem's own J at its ``inputs``; an answer that is not
        finite or not feasible is never ``"optimal"``.

    Raises
    ------
    UnsupportedProblemError
        The method (or route) cannot honour a part of the problem.
    InvalidInputError
        Bad options or start.
    SolverNotFoundError
        Unknown method or backend.
    """
    problem = as_problem(problem)
    entry = resolve(method, problem)
    guess = options.pop("initial_guess", None)
    settings = entry.make_settings(options)
    check_method(entry, problem, backend)
    memory.check(problem, entry, backend if backend is not None or not entry.uses_backend
                 else default_route(problem.input_set == "norm"))
    z0 = problem.default_guess().reshape(-1) if guess is None else problem.check_guess(guess)
    limit = getattr(settings, "time_limit", math.inf)
    started = time.perf_counter()
    request = SolveRequest(settings, z0, backend, workspace, started + limit if limit < math.inf else math.inf,
                           entry.name)
    try:
        result = entry.function(problem, request)
    except RelaxmpcError:
        raise
    except Exception as exc:  # a method's own exception must not leak out (no raw TypeError/ValueError)
        raise SolverError(f"method {entry.name!r} failed: {type(exc).__name__}: {' '.join(str(exc).split())}"
                          [:300]) from exc
    return finalize(problem, entry, result, time.perf_counter() - started)


def finalize(problem: MPCProblem, entry: Method, result, wall: float) -> SolveResult:
    """Make a method's result the truth about ``problem``: the objective is the problem's own J
    at the inputs, and a non-finite or infeasible answer is not ``optimal``."""
    if not isinstance(result, SolveResult):
        raise SolverError(f"method {entry.name!r} returned {type(result).__name__}, not a SolveResult")
    try:
        U = np.asarray(result.inputs, dtype=float).reshape(problem.input_shape)
    except (TypeError, ValueError):
        raise SolverError(f"method {entry.name!r} returned inputs of shape {np.shape(result.inputs)}, "
                          f"expected {problem.input_shape}") from None
    result.inputs = U
    if result.status not in STATUSES:
        raise SolverError(f"method {entry.name!r} returned the unknown status {result.status!r}")
    finite = bool(np.isfinite(U).all())
    limits = problem.input_limits
    if result.status == "optimal" and finite and limits is not None and not getattr(result, "_within", False) \
            and not limits.within(problem, U):
        # judged relative to each limit: a plan 35x over a limit of 1e-12 is not within 1e-6 absolute
        result.status = "solver_error"
        result.message = "the answer exceeds the input limits (relative to the limits themselves)" + \
            (f" ({result.message})" if result.message else "")
        result._verified = False
    if finite and getattr(result, "_verified", False):
        # a built-in path that evaluated J with the problem's own evaluation at a point it checked
        # feasible (the compiled distance SCP): nothing to recompute
        result.method = entry.name
        result.wall_time = wall
        return result
    result.objective = problem.objective(U) if finite else math.nan
    if result.status == "optimal":
        if not finite or not math.isfinite(result.objective):
            result.status = "solver_error"
            result.message = ("non-finite answer" if not finite else "the objective overflows at the answer") + \
                (f" ({result.message})" if result.message else "")
        else:
            violation = problem.constraint_violation(U)
            if violation > FEASIBILITY_TOL:
                result.status = "solver_error"
                result.message = f"the answer violates the constraints by {violation:.3g}"
    result.method = entry.name
    result.wall_time = wall
    return result


def _register_builtins() -> None:
    from .qp import QPSettings, solve_qp
    from .scp import SCPSettings, solve_scp
    from .slsqp import SLSQPSettings, solve_slsqp

    scp_caps = Capabilities(forms={"least-squares", "smooth", "l1"})
    for name, preset, text in (
            ("scp", {}, "trust-region sequential convex programming (Newton QPs, convexified where indefinite), "
                        "best of 3 starts"),
            ("scp-gn", {"model": "gauss-newton"}, "scp on the Gauss-Newton model alone (linearized residuals)"),
            ("scp-local", {"starts": 1}, "scp from the given start alone (the closed loop's warm-started solve)"),
            ("scp-convex", {"model": "convexified", "max_iterations": 300},
             "SCP with Gauss-Newton plus the PSD part of the exact Hessian (convexified SQP)"),
            ("scp-newton", {"model": "newton"}, "scp's default model by name: the exact Hessian, convexified where "
                                                "indefinite"),
            ("scp-multistart", {"starts": 6}, "SCP from the given start, zero, the held inputs and seeded random "
                                              "starts; the best")):
        register_method(name, solve_scp, SCPSettings, scp_caps, text, preset, uses_backend=True, memory="structured")
    register_method("qp", solve_qp, QPSettings, Capabilities(convex_only=True),
                    "a convex problem (centroid, absolute) as one exact QP", uses_backend=True, memory="structured")
    register_method("slsqp", solve_slsqp, SLSQPSettings, Capabilities(custom_evaluation=True),
                    "SciPy SLSQP on the problem's own objective, gradient and constraints", memory="dense")
    try:  # optional: the IPOPT reference needs CasADi (the "ipopt" extra)
        import casadi  # noqa: F401
    except ImportError:  # pragma: no cover
        pass
    else:
        from .fatrop import FATROP_CAPABILITIES, FatropSettings, solve_fatrop
        from .ipopt import IPOPT_CAPABILITIES, IpoptSettings, solve_ipopt

        register_method("ipopt", solve_ipopt, IpoptSettings, IPOPT_CAPABILITIES,
                        "CasADi + IPOPT, exact Hessian, NLP from the problem's terms (reference); starts='best' for "
                        "the best-known mode", memory="nlp")
        register_method("fatrop", solve_fatrop, FatropSettings, FATROP_CAPABILITIES,
                        "CasADi + FATROP on the staged (multiple-shooting) formulation", memory="nlp")
    import importlib.util

    from .global_ import CAPABILITIES as GLOBAL_CAPABILITIES
    from .global_ import GlobalSettings, solve_gurobi, solve_scip

    if importlib.util.find_spec("gurobipy") is not None:  # optional: the "gurobi" extra
        register_method("gurobi", solve_gurobi, GlobalSettings, GLOBAL_CAPABILITIES,
                        "Gurobi (NonConvex=2) on the distance MPC as a QCQP: proven global optimum or time_limit "
                        "(reference; size-limited licence from pip)", memory="nlp")
    if importlib.util.find_spec("pyscipopt") is not None:  # optional: the "scip" extra
        register_method("scip", solve_scip, GlobalSettings, GLOBAL_CAPABILITIES,
                        "SCIP (spatial branch and bound) on the distance MPC as a QCQP: proven global optimum or "
                        "time_limit (reference)", memory="nlp")
    from .branch_bound import BranchBoundSettings, solve_global

    register_method("global", solve_global, BranchBoundSettings, GLOBAL_CAPABILITIES,
                    "relaxmpc's spatial branch and bound (convex underestimators, bound tightening, SCP "
                    "heuristic): proven global optimum with an exact bound, or time_limit", memory="dense")
    from .relaxed import RELAXED_CAPABILITIES, RelaxedSCPSettings, solve_scp_relaxed

    register_method("scp-relaxed", solve_scp_relaxed, RelaxedSCPSettings, RELAXED_CAPABILITIES,
                    "SCP started from the candidate of a convex relaxation (shor-rlt by default)", uses_backend=True,
                    memory="cvxpy")


_register_builtins()
