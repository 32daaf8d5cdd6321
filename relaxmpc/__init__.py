"""relaxmpc: formation-tracking MPC of robot fleets, distance-based (SCP) and centroid-based (QP),
built from composable parts (models, cost terms, constraints) that every method honours or refuses."""

from . import (
    limits,
    sim,  # noqa: E402,I001 (the closed loop builds on everything above)
)
from .capabilities import Capabilities
from .constraints import (
    CONSTRAINTS,
    BearingCone,
    Constraint,
    InputLimits,
    LinearInputConstraint,
    LinearPositionConstraint,
    MinimumDistance,
    NonlinearConstraint,
)
from .errors import (
    InvalidInputError,
    RelaxmpcError,
    ResourceLimitError,
    SolverError,
    SolverNotFoundError,
    UnsupportedProblemError,
)
from .formation import Formation, Graph
from .instances import load_instance, save_instance
from .limits import set_limits
from .models import MODELS, DiscreteTimeModel, Model, SingleIntegrator, Trajectory, Unicycle
from .problems import AbsoluteMPC, CentroidMPC, DistanceMPC, MPCProblem, RigidityWarning
from .qp import ROUTES
from .registry import Registry
from .relaxations import RELAXATIONS, BoundResult, Relaxation, bound, register_relaxation
from .sim import (  # noqa: E402
    PATHS,
    PLANTS,
    STRATEGIES,
    Scenario,
    SimulationLog,
    load_scenario,
    paper_scenario,
    simulate,
)
from .solvers import METHODS, Method, SolveRequest, register_method, solve
from .solvers.result import STATUSES, SolveResult
from .terms import (
    COSTS,
    AbsoluteTracking,
    BearingTracking,
    CentroidTracking,
    CostTerm,
    DistanceTracking,
    InputMagnitude,
    InputRate,
    LeastSquaresCost,
    LeastSquaresTerm,
    SmoothCost,
    SmoothTerm,
    TermGradient,
    TermJacobian,
)

__all__ = [
    "AbsoluteMPC", "AbsoluteTracking", "BearingCone", "BearingTracking", "BoundResult", "CONSTRAINTS", "COSTS",
    "Capabilities", "CentroidMPC", "CentroidTracking", "Constraint", "CostTerm", "DiscreteTimeModel",
    "DistanceMPC", "DistanceTracking", "Formation", "Graph", "InputLimits", "InputMagnitude", "InputRate",
    "InvalidInputError", "LeastSquaresCost", "LeastSquaresTerm", "LinearInputConstraint",
    "LinearPositionConstraint", "METHODS", "MODELS", "MPCProblem", "Method", "MinimumDistance", "Model",
    "NonlinearConstraint", "PATHS", "PLANTS", "RELAXATIONS", "ROUTES", "Registry", "Relaxation", "RelaxmpcError",
    "ResourceLimitError", "RigidityWarning", "STATUSES", "STRATEGIES", "Scenario", "SimulationLog",
    "SingleIntegrator", "SmoothCost", "SmoothTerm", "SolveRequest", "SolveResult", "SolverError",
    "SolverNotFoundError", "TermGradient", "TermJacobian", "Trajectory", "Unicycle", "UnsupportedProblemError",
    "bound", "limits", "load_instance", "load_scenario", "paper_scenario", "register_method",
    "register_relaxation", "save_instance", "set_limits", "sim", "simulate", "solve",
]
__version__ = "0.2.0"
