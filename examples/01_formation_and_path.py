"""
A new formation on a new path
=============================

A five-robot arrow held around a leader that drives a circle, with a minimally rigid interaction
graph: the formation, the graph, the path and the start are all user choices, made through the
public API. The distance and centroid strategies are compared on it.
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"

# an arrow: the leader at the tip, two followers on each side behind it (frame R: x ahead)
arrow = np.array([[0.0, 0.0], [-1.2, 1.0], [-1.2, -1.0], [-2.4, 2.0], [-2.4, -2.0]])
formation = rm.Formation.from_positions(arrow, edges=rm.Graph.minimally_rigid(5).edges)
print("rigid:", formation.check_rigid().ok, "| edges:", formation.graph.edges)

scenario = rm.Scenario(
    formation=formation,
    initial_positions=np.array([[0.0, 0.0], [-1.0, 2.0], [1.0, -2.0], [-2.0, 3.0], [2.0, -3.0]]),
    path=rm.sim.CirclePath(radius=6.0, speed=1.5),
    duration=4.0 if QUICK else 12.0,
    v_lim=3.0,
    name="arrow on a circle",
)

logs = [rm.simulate(scenario, strategy) for strategy in ("distance", "centroid")]
for log in logs:
    m = log.metrics()
    print(f"{log.strategy:>9}: converged in {m['conv_time_s']:.2f} s, energy {m['energy']:.1f}, "
          f"final error {m['final_error_m']:.3f} m")

fig = plotting.trajectories_figure(logs, ["distance, circle path", "centroid, circle path"])
