"""The paper's distance problem in the data form the relaxations work on (edge vectors,
squared targets, weights and uniform limits), recognized from a problem's parts."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..modelling.constraints import InputLimits
from ..modelling.formation import Graph
from ..modelling.models import SingleIntegrator
from ..modelling.problems import MPCProblem
from ..modelling.terms import DistanceTracking, InputRate


@dataclass(frozen=True)
class DistanceParts:
    """The data of a problem that is exactly the paper's distance MPC (SPEC §3): one
    :class:`~relaxmpc.modelling.terms.DistanceTracking` term, one :class:`~relaxmpc.modelling.terms.InputRate` term,
    uniform box or norm :class:`~relaxmpc.modelling.constraints.InputLimits`, the single integrator, no
    drift and no overridden evaluation. The relaxations and the moment bound work on this form
    (the solvers do not: they evaluate any problem through its parts)."""

    edges: tuple
    distances: np.ndarray
    squared_targets: np.ndarray
    q: float
    r: float
    v_lim: float
    rate_limit: float
    input_set: str
    free_features: np.ndarray  # (Np, m, 2): edge vectors with every follower input zero
    incidence_rows: np.ndarray  # S = Hᵀ (m x N)



def distance_parts(problem: MPCProblem) -> DistanceParts | None:
    """:class:`DistanceParts` of ``problem``, or None when it has any other part."""
    cached = problem.__dict__.get("_distance_parts", False)
    if cached is not False:
        return cached
    parts = None
    terms = problem.costs
    cons = problem.constraints
    if (len(terms) == 2 and type(terms[0]) is DistanceTracking and type(terms[1]) is InputRate
            and len(cons) == 1 and type(cons[0]) is InputLimits and cons[0].uniform_limits
            and isinstance(problem.model, SingleIntegrator) and problem.drift is None
            and not problem.custom_evaluation()):
        t, lim = terms[0], cons[0]
        S = Graph(problem.n_robots, t.edges).incidence().T
        P = np.repeat(problem.positions[None], problem.prediction_horizon, axis=0)
        P[:, 0, :] = problem.leader_positions
        free = np.einsum("rn,knd->krd", S, P)
        parts = DistanceParts(t.edges, t.distances, t.squared_targets, t.weight, terms[1].weight,
                              float(lim.upper[0]), float(lim.rate[0]), lim.set, free, S)
    object.__setattr__(problem, "_distance_parts", parts)
    return parts
