"""
A time-varying formation: the fleet grows by a third at t = 3 s
================================================================

The problem builder decides what each sample's MPC aims at. Here it wraps the distance strategy
and scales the desired distances from t = 3 s on (the triangle's legs go from 1.5 m to 2 m). The
metrics read the formation each sample actually targeted, so the run converges twice and reports
the second convergence.
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
SWITCH = 3.0  # s
distance = rm.STRATEGIES["distance"]


def growing(context):
    """The distance MPC, aiming at a formation 4/3 larger from SWITCH on."""
    problem = distance(context)
    scale = 1.0 if context.t < SWITCH else 4.0 / 3.0
    return problem.replace(desired_distances=problem.desired_distances * scale)


scenario = rm.paper_scenario(duration=6.0 if QUICK else 10.0)
log = rm.simulate(scenario, builder=growing)
m = log.metrics()
print(f"converged (to the grown formation) at {m['conv_time_s']:.2f} s, final error {m['final_error_m']:.4f} m")
k = int(round(SWITCH / scenario.sample_time))
print(f"error just before the switch {log.error[k - 1]:.4f} m, just after {log.error[k]:.4f} m")
lengths = np.linalg.norm(log.positions[-1, 1:] - log.positions[-1, 0], axis=1)
print("final leader-follower distances:", np.round(lengths, 3), "(target 2.0)")
fig = plotting.error_figure([log], ["distances x 4/3 from t = 3 s"])
