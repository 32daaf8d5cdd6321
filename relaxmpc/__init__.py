"""relaxmpc: formation-tracking MPC of robot fleets, distance-based (SCP) and centroid-based (QP)."""

from .errors import InvalidInputError, RelaxmpcError, SolverError, SolverNotFoundError
from .formation import Formation, Graph
from .instances import load_instance, save_instance
from .problems import CentroidMPC, DistanceMPC
from .relaxations import BoundResult, bound
from .solvers import METHODS, solve
from .solvers.result import SolveResult

__all__ = [
    "BoundResult", "CentroidMPC", "DistanceMPC", "bound", "Formation", "Graph", "InvalidInputError", "METHODS",
    "RelaxmpcError", "SolveResult", "SolverError", "SolverNotFoundError", "load_instance",
    "save_instance", "solve",
]
__version__ = "0.1.0"
