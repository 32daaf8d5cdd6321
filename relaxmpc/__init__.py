"""relaxmpc: formation-tracking MPC of robot fleets, distance-based (SCP) and centroid-based (QP),
built from composable parts (models, cost terms, constraints) that every method honours or refuses.

The public names below are loaded on first use (PEP 562), so that ``import relaxmpc`` and the
command line's ``--help`` load no solver stack and no compiled kernel they do not need.
"""

from __future__ import annotations

import importlib

__version__ = "0.3.0"

_NAMES = {
    "relaxmpc.modelling.capabilities": ("Capabilities",),
    "relaxmpc.modelling.constraints": ("CONSTRAINTS", "BearingCone", "Constraint", "InputLimits", "KeepOut",
                                       "LinearInputConstraint", "LinearPositionConstraint", "MinimumDistance",
                                       "NonlinearConstraint"),
    "relaxmpc.errors": ("InvalidInputError", "RelaxmpcError", "ResourceLimitError", "SolverError",
                        "SolverNotFoundError", "UnsupportedProblemError"),
    "relaxmpc.distributed": ("DistributedController", "DistributedSettings"),
    "relaxmpc.modelling.formation": ("Formation", "Graph"),
    "relaxmpc.instances": ("load_instance", "save_instance"),
    "relaxmpc.limits": ("set_limits",),
    "relaxmpc.modelling.models": ("MODELS", "DiscreteTimeModel", "Model", "SingleIntegrator", "Trajectory",
                                  "Unicycle"),
    "relaxmpc.modelling.problems": ("AbsoluteMPC", "CentroidMPC", "DistanceMPC", "MPCProblem", "RigidityWarning"),
    "relaxmpc.modelling.template": ("ProblemTemplate",),
    "relaxmpc.qp": ("ROUTES",),
    "relaxmpc.registry": ("Registry",),
    "relaxmpc.relaxations": ("RELAXATIONS", "BoundResult", "Relaxation", "bound", "register_relaxation"),
    "relaxmpc.sim": ("PATHS", "PLANTS", "STRATEGIES", "Scenario", "SimulationLog", "load_scenario",
                     "paper_scenario", "simulate"),
    "relaxmpc.solvers": ("METHODS", "Method", "SolveRequest", "register_method", "solve"),
    "relaxmpc.solvers.result": ("STATUSES", "SolveResult"),
    "relaxmpc.solvers.branch_bound": ("certify",),
    "relaxmpc.modelling.terms": ("COSTS", "AbsoluteTracking", "BearingTracking", "CentroidTracking", "CostTerm",
                                 "DistanceTracking", "InputMagnitude", "InputRate", "L1Cost", "L1Effort", "L1Term",
                                 "LeastSquaresCost",
                                 "LeastSquaresTerm", "PairTerm", "SmoothCost", "SmoothTerm", "TermGradient",
                                 "TermJacobian"),
}
_MODULES = ("limits", "sim", "distributed", "metrics", "plotting", "paper", "qp", "solvers", "relaxations", "modelling",
            "studies", "kernels", "results", "io")
_SUBMODULE_HOME = {"plotting": "relaxmpc.studies.plotting"}
_WHERE = {name: module for module, names in _NAMES.items() for name in names}

__all__ = sorted([*_WHERE, "limits", "sim"])


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is not None:
        value = getattr(importlib.import_module(module), name)
    elif name in _MODULES:
        value = importlib.import_module(_SUBMODULE_HOME.get(name, f"relaxmpc.{name}"))
    else:
        raise AttributeError(f"module 'relaxmpc' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE) | set(_MODULES))
