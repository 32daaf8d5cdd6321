"""
A new robot model: unicycle followers
=====================================

Followers with differential drive: state (x, y, θ), inputs (v, ω) with their own limits. The MPC
predicts with :class:`relaxmpc.Unicycle` (a discrete-time model given by its step function and
Jacobians, so SCP linearizes it; IPOPT gets its CasADi expression), and the plant integrates the
same unicycles. Any user model is a :class:`relaxmpc.DiscreteTimeModel` with a step function and
its Jacobians.
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
model = rm.Unicycle(v_max=3.0, omega_max=2.0, a_max=15.0, alpha_max=30.0)
scenario = rm.paper_scenario(
    model=model, input_limits=model.input_limits(0.05), plant=rm.sim.UnicyclePlant(model),
    initial_headings=(0.0, 0.3, -0.3), duration=3.0 if QUICK else 10.0, v_lim=3.0)
log = rm.simulate(scenario, "distance")
m = log.metrics()
print(f"unicycle MPC: converged in {m['conv_time_s']:.2f} s, energy (sum of |v|) {m['energy']:.1f}, "
      f"final error {m['final_error_m']:.3f} m")
print("largest |omega| applied:", float(np.max(np.abs(log.inputs[:, 1:, 1]))), "rad/s")

# the same MPC problem solved by SCP and by IPOPT from the same start agree
problem = rm.sim.initial_problem(scenario)
for method in ("scp-local", "ipopt"):
    try:
        r = rm.solve(problem, method=method)
        print(f"{method:>9}: J = {r.objective:.6f} ({r.status})")
    except rm.RelaxmpcError as exc:  # without CasADi
        print(f"{method:>9}: {exc}")
fig = plotting.trajectories_figure([log], ["unicycle followers (distance MPC on the unicycle model)"])
