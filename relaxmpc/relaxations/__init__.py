"""Convex relaxations that bound the distance MPC from below: the registry :data:`~relaxmpc.RELAXATIONS`,
:func:`~relaxmpc.register_relaxation` and :func:`~relaxmpc.bound`.

Built in (all on the paper's distance problem, :func:`~relaxmpc.relaxations.parts.distance_parts`):
``"shor"`` and ``"shor-rlt"`` (:mod:`~relaxmpc.relaxations.shor`) and ``"moment2"``, the sparse
order-2 moment relaxation with an exact SOS certificate (:mod:`~relaxmpc.relaxations.moments`).
A relaxation is a function ``function(problem, solver) -> BoundResult`` whose problem has passed
its :class:`~relaxmpc.modelling.capabilities.Capabilities`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..errors import InvalidInputError, RelaxmpcError, SolverError, SolverNotFoundError, UnsupportedProblemError
from ..modelling.capabilities import Capabilities
from ..modelling.problems import DistanceMPC, as_problem
from ..registry import Registry
from .parts import distance_parts
from .result import BoundResult

SDP_SOLVERS = ("clarabel", "scs")


def _paper_distance_problem(problem) -> list[str]:
    if distance_parts(problem) is None:
        return ["a problem other than the paper's distance MPC (exactly a distance term, an input-rate term, "
                "uniform input limits, the single integrator, no drift)"]
    return []


PAPER_DISTANCE = Capabilities(models={"single-integrator"}, costs={"distance", "input-rate"}, forms={"least-squares"},
                              constraints={"input-limits"}, check=_paper_distance_problem)
PAPER_DISTANCE_BOX = Capabilities(models={"single-integrator"}, costs={"distance", "input-rate"},
                                  forms={"least-squares"}, constraints={"input-limits"}, input_sets={"box"},
                                  check=_paper_distance_problem)


@dataclass(frozen=True)
class Relaxation:
    """A registered relaxation: ``function(problem, solver) -> BoundResult``, what it accepts and
    which SDP solvers it can use."""

    name: str
    function: Callable[..., BoundResult]
    capabilities: Capabilities = PAPER_DISTANCE
    description: str = ""
    solvers: tuple = SDP_SOLVERS


RELAXATIONS: Registry[Relaxation] = Registry("relaxation")
"""Registered relaxations by name."""


def register_relaxation(name: str, function: Callable, capabilities: Capabilities = PAPER_DISTANCE,
                        description: str = "", solvers: tuple = SDP_SOLVERS, replace: bool = False) -> Relaxation:
    """Register a relaxation; it becomes available to :func:`~relaxmpc.bound`, ``relaxmpc compare --bounds``,
    ``simulate --bounds`` and ``scp-relaxed``."""
    entry = Relaxation(name, function, capabilities, description, tuple(solvers))
    RELAXATIONS.register(name, entry, replace=replace)
    return entry


def as_distance_problem(problem) -> DistanceMPC:
    """The paper's distance problem as a :class:`~relaxmpc.modelling.problems.DistanceMPC` (the same
    problem rebuilt from its parts when it was composed by hand)."""
    if isinstance(problem, DistanceMPC) and problem.is_paper_problem:
        return problem
    parts = distance_parts(problem)
    return DistanceMPC(positions=problem.positions, previous_inputs=problem.previous_inputs,
                       leader_inputs=problem.leader_inputs, prediction_horizon=problem.prediction_horizon,
                       control_horizon=problem.control_horizon, sample_time=problem.sample_time,
                       initial_guess=problem.initial_guess, edges=parts.edges, desired_distances=parts.distances,
                       q=parts.q, r=parts.r, v_lim=parts.v_lim, a_lim=parts.rate_limit / problem.sample_time,
                       input_set=parts.input_set)


def check_relaxation(name: str, problem=None, solver: str = "clarabel") -> Relaxation:
    """The relaxation called ``name``, after checking it accepts ``problem`` (if given) and
    ``solver``."""
    entry = RELAXATIONS[name]
    if solver == "clarabel" and solver not in entry.solvers:  # the default: the relaxation's own solver
        solver = entry.solvers[0]
    if solver not in entry.solvers:
        raise SolverNotFoundError(f"relaxation {name!r} uses the SDP solvers {', '.join(entry.solvers)}, "
                                  f"not {solver!r}")
    if problem is not None:
        parts = entry.capabilities.unsupported(problem)
        if parts:
            raise UnsupportedProblemError(name, parts)
    return entry


def bound(problem, relaxation: str = "shor-rlt", solver: str = "clarabel") -> BoundResult:
    """A lower bound on the problem's J over its feasible set by a registered relaxation.

    Parameters
    ----------
    problem : MPCProblem
        The paper's distance MPC for the built-in relaxations (others may accept more).
    relaxation : str
        A name in :data:`~relaxmpc.RELAXATIONS` (built in: ``"shor"``, ``"shor-rlt"``, ``"moment2"``).
    solver : {"clarabel", "scs"}
        The SDP solver (only Clarabel's answers can be certified).

    Returns
    -------
    BoundResult
    """
    from ..solvers.memory import refuse_above, relaxation_bytes

    problem = as_problem(problem)
    entry = check_relaxation(relaxation, problem, solver)
    refuse_above(relaxation_bytes(problem, relaxation), f"the {relaxation!r} bound of this problem")
    if solver not in entry.solvers:
        solver = entry.solvers[0]
    try:
        result = entry.function(problem, solver)
    except RelaxmpcError:
        raise
    except Exception as exc:
        raise SolverError(f"relaxation {relaxation!r} failed: {type(exc).__name__}: "
                          f"{' '.join(str(exc).split())}"[:300]) from exc
    if not isinstance(result, BoundResult):
        raise SolverError(f"relaxation {relaxation!r} returned {type(result).__name__}, not a BoundResult")
    return result


def _shor(kind: str):
    def function(problem, solver):
        from .shor import bound_shor

        return bound_shor(as_distance_problem(problem), kind, solver)

    return function


def _moment2(problem, solver):
    from .moments import bound_moment2

    return bound_moment2(as_distance_problem(problem), "moment2", solver)


register_relaxation("shor", _shor("shor"), PAPER_DISTANCE, "Shor's semidefinite lift of z zᵀ")
register_relaxation("shor-rlt", _shor("shor-rlt"), PAPER_DISTANCE_BOX,
                    "Shor plus reformulation-linearization cuts of every pair of box and rate rows")
register_relaxation("moment2", _moment2, PAPER_DISTANCE_BOX,
                    "sparse order-2 moment relaxation, exact SOS certificate")

def _global(method: str):
    def function(problem, solver):
        from ..solvers.global_ import bound_with

        return bound_with(method)(problem, solver)

    return function


def _register_global() -> None:
    """The dual bounds of the global solvers, when their (optional) packages are installed."""
    import importlib.util

    from ..modelling.capabilities import GLOBAL_QCQP as capabilities
    register_relaxation("global", _global("global"), capabilities,
                        "relaxmpc's branch and bound: the exact lower bound it proves", solvers=("branch-and-bound",))
    for method, package, text in (("gurobi", "gurobipy", "Gurobi's dual bound (spatial branch and bound, NonConvex=2)"),
                                  ("scip", "pyscipopt", "SCIP's dual bound (spatial branch and bound)")):
        if importlib.util.find_spec(package) is not None:
            register_relaxation(method, _global(method), capabilities, text, solvers=(method,))


_register_global()

__all__ = ["BoundResult", "InvalidInputError", "RELAXATIONS", "Relaxation", "bound", "check_relaxation",
           "register_relaxation"]
