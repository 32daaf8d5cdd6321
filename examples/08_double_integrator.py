"""
A model with velocity states: double-integrator followers
=========================================================

Followers whose inputs are accelerations: state (x, y, vx, vy). The model is a
:class:`relaxmpc.DiscreteTimeModel` given by its step function and Jacobians, and it declares how
each state enters the leader's frame R (``state_kinds``: the position is translated and rotated,
the velocity rotated). A model with more than the position states that declares nothing is
refused by the closed loop, never rotated wrongly. :class:`relaxmpc.sim.ModelPlant` moves the
followers by the same model.
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"


def step(x, u, dt):
    """Positions advance by the velocities, velocities by the accelerations (forward Euler)."""
    return np.column_stack([x[:, :2] + dt * x[:, 2:], x[:, 2:] + dt * u])


def jacobians(x, u, dt):
    F = len(x)
    A = np.broadcast_to(np.eye(4), (F, 4, 4)).copy()
    A[:, 0, 2] = A[:, 1, 3] = dt
    B = np.zeros((F, 4, 2))
    B[:, 2, 0] = B[:, 3, 1] = dt
    return A, B


model = rm.DiscreteTimeModel(step, jacobians, state_dim=4, input_dim=2, rotating_inputs=True,
                             state_kinds=("px", "py", "vx", "vy"), name="double-integrator")
scenario = rm.paper_scenario(model=model, plant=rm.sim.ModelPlant(model), v_lim=20.0, a_lim=400.0,
                             duration=4.0 if QUICK else 10.0)
log = rm.simulate(scenario, "distance")
m = log.metrics()
print(f"double integrators: converged in {m['conv_time_s']:.2f} s, final error {m['final_error_m']:.4f} m, "
      f"{log.failures} fallbacks")

# without the declaration the loop refuses the model, naming it
undeclared = rm.DiscreteTimeModel(step, jacobians, state_dim=4, input_dim=2, rotating_inputs=True,
                                  name="double-integrator")
try:
    rm.simulate(scenario.with_(model=undeclared, plant=rm.sim.ModelPlant(undeclared)), "distance")
except rm.InvalidInputError as exc:
    print("refused:", exc)
fig = plotting.trajectories_figure([log], ["double-integrator followers (distance MPC on their model)"])
