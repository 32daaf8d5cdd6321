"""
A new constraint: keeping robots apart
======================================

A minimum separation between every pair of robots is a nonconvex constraint; SCP linearizes it
inside the trust region at each step (with an exact penalty so that a linearization it cannot meet
yet does not stall it). In the paper's run the leader and follower 2 come within 0.93 m of each
other on the way into formation; here they must stay 1.2 m apart, and a user constraint given by
function and Jacobian (:class:`relaxmpc.NonlinearConstraint`) keeps every follower within 1.8 m
of the leader as well. The MPC uses the "norm" input set, the plant's own saturation: with the
paper's box limits the plant clips diagonal commands the MPC planned with, the robots leave the
predicted positions, and the constraint is violated by a few centimetres (1.171 m, with 11
infeasible solves, measured).
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
R = 1.8


def within_reach(t):
    """||p_i - p_0||² - R² <= 0 for every follower and step."""
    rel = t.positions[:, 1:, :] - t.positions[:, :1, :]
    return (np.sum(rel**2, axis=2) - R**2).reshape(-1)


def within_reach_jacobian(t):
    Np, N = t.positions.shape[:2]
    J = np.zeros((Np * (N - 1), Np * N * 2))
    for k in range(Np):
        for f in range(1, N):
            rel = t.positions[k, f] - t.positions[k, 0]
            row = k * (N - 1) + f - 1
            J[row, (k * N + f) * 2:(k * N + f) * 2 + 2] = 2 * rel
            J[row, (k * N) * 2:(k * N) * 2 + 2] = -2 * rel
    return rm.TermJacobian(positions=J)


constraints = (rm.MinimumDistance(distance=1.2),
               rm.NonlinearConstraint(within_reach, within_reach_jacobian, name="within-reach"))
scenario = rm.paper_scenario(duration=3.0 if QUICK else 8.0, extra_constraints=constraints, input_set="norm")
log = rm.simulate(scenario, "distance")
gaps = np.linalg.norm(log.positions[:, :, None, :] - log.positions[:, None, :, :], axis=-1)
closest = np.min(gaps[:, np.triu_indices(3, 1)[0], np.triu_indices(3, 1)[1]], axis=1)
print(f"closest pair over the run: {closest.min():.3f} m (limit 1.2 m; 0.929 m without the constraint)")
print(f"farthest follower from the leader: {np.max(gaps[:, 0, 1:]):.2f} m (limit {R} m)")
print("metrics:", {k: round(v, 3) for k, v in log.metrics().items() if k in ("conv_time_s", "energy")})
fig = plotting.trajectories_figure([log], ["minimum distance 1.2 m, followers within 1.8 m"])
