"""Named experiments: the paper's scenario problems and its reproduction (tables, figures)."""

from __future__ import annotations

import numpy as np

from .sim import paper_scenario
from .sim.loop import mpc_problem


def paper_problem(strategy: str = "distance", v_lim: float = 5.0):
    """The MPC problem of the paper scenario at t = 0 (SPEC §4): all inputs zero."""
    sc = paper_scenario(v_lim=v_lim)
    N = sc.formation.graph.n_robots
    problem, _ = mpc_problem(sc, strategy, 0.0, sc.initial_positions, np.zeros((N, 2)))
    return problem
