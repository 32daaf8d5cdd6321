"""
A disturbance and an estimator: offset-free MPC
===============================================

Each follower is pushed by its own constant drift (a current, a wheel bias): the plant is
:class:`relaxmpc.sim.SingleIntegratorPlant` with a :class:`relaxmpc.sim.ConstantDrift`. The
plain MPC predicts without it and keeps a static formation error; with
:class:`relaxmpc.sim.DriftEstimator` the leader estimates each robot's drift from measured
against predicted motion, the estimate enters the prediction (``MPCProblem.drift``), and the
disturbance's static error goes away. What remains on the paper's sine path is the error the
MPC has in the bends without any disturbance (the undisturbed run is printed beside).
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
drift = rm.sim.ConstantDrift(velocities=[[0.0, 0.0], [0.3, -0.2], [-0.1, 0.4]])
scenario = rm.paper_scenario(plant=rm.sim.SingleIntegratorPlant(disturbance=drift), duration=4.0 if QUICK else 10.0)
logs = {"no drift": rm.simulate(scenario.with_(plant=None), "distance"),
        "plain": rm.simulate(scenario, "distance"),
        "offset-free": rm.simulate(scenario, "distance", estimator=rm.sim.DriftEstimator(gain=0.5))}
for name, log in logs.items():
    last = log.times >= log.times[-1] - 2.0
    print(f"{name:>11}: static error over the last 2 s {np.mean(log.error[last]):.4f} m")
est = logs["offset-free"].estimates[-1]
print("estimated drift (world frame):", np.round(est, 3).tolist())
fig = plotting.trajectories_figure([logs["plain"], logs["offset-free"]], ["plain MPC", "offset-free MPC"])
