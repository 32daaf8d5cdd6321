"""The paper's scenarios and problems (SPEC §4, Table I): the Section IV runs, the five-robot
variant and the MPC problem at t = 0; shared by the reproduction, its scans and the extensions."""

from __future__ import annotations

import numpy as np

from ..modelling.formation import Formation
from ..sim import Scenario, paper_scenario
from ..sim.loop import mpc_problem

SECTION_IV_MODE = "warm-start"  # the first round's Table II, kept (the newer tables sit beside it)


def paper_problem(strategy: str = "distance", v_lim: float = 5.0):
    """The MPC problem of the paper scenario at t = 0 (SPEC §4): all inputs zero."""
    sc = paper_scenario(v_lim=v_lim)
    N = sc.formation.graph.n_robots
    problem, _ = mpc_problem(sc, strategy, 0.0, sc.initial_positions, np.zeros((N, 2)))
    return problem


def section_iv_scenario(v_lim: float = 5.0, **changes) -> Scenario:
    """The paper scenario as the Section IV reproduction runs it: SPEC defaults, solved in the
    ``warm-start`` mode (Table II as first reproduced; the other modes are in ``table2_modes``)."""
    return paper_scenario(v_lim=v_lim, **{"solve_mode": SECTION_IV_MODE, **changes})


def five_robot_scenario(v_lim: float = 5.0) -> Scenario:
    """N = 5 (Table I): a regular pentagon of side 1.5 m with the leader at its rear vertex,
    complete graph; robots start on the line 1 m above the path start, 1.5 m apart."""
    return section_iv_scenario(
        v_lim=v_lim, formation=Formation.regular_polygon(5, side=1.5),
        initial_positions=np.array([[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0], [-3.0, 1.0], [3.0, 1.0]]),
        name="five_robots")
