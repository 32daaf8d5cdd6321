"""
A new cost term: regulating the formation's orientation
=======================================================

The distance strategy leaves the formation free to rotate about the leader (Table III): the
paper calls its follower trajectories "seemingly arbitrary". A bearing-tracking term on the two
leader-follower edges adds the missing orientation regulation; it is a least-squares term, so every
SCP model and the IPOPT reference honour it. A user term works the same way: here the same idea is
written from scratch with :class:`relaxmpc.LeastSquaresTerm` (residuals and their Jacobian in the
predicted positions) and checked against the built-in term.
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import metrics, plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
duration = 3.0 if QUICK else 10.0
formation = rm.Formation.isosceles()
builtin = rm.BearingTracking.from_formation(formation, weight=2.0)  # edges (0, 1) and (0, 2)


def residuals(t):
    """x_e - |x_e| b_e for the two leader edges, every step (the built-in's definition)."""
    x = t.positions[:, 1:3, :] - t.positions[:, :1, :]  # (Np, 2, 2)
    b = builtin.bearings
    return (x - np.linalg.norm(x, axis=2, keepdims=True) * b[None]).reshape(-1)


def jacobian(t):
    Np, N = t.positions.shape[:2]
    J = np.zeros((Np * 2 * 2, Np * N * 2))
    for k in range(Np):
        for e, robot in enumerate((1, 2)):
            x = t.positions[k, robot] - t.positions[k, 0]
            D = np.eye(2) - np.outer(builtin.bearings[e], x / np.linalg.norm(x))
            rows = slice((k * 2 + e) * 2, (k * 2 + e) * 2 + 2)
            J[rows, (k * N + robot) * 2:(k * N + robot) * 2 + 2] = D
            J[rows, (k * N) * 2:(k * N) * 2 + 2] = -D
    return rm.TermJacobian(positions=J)


mine = rm.LeastSquaresTerm(residuals, jacobian, weight=2.0, name="my-bearing")

# the same problem with either term: the same answer
base = rm.sim.initial_problem(rm.paper_scenario(), "distance")
a = rm.solve(base.with_costs(builtin), method="scp-local")
b = rm.solve(base.with_costs(mine), method="scp-local")
print(f"built-in term J = {a.objective:.6f}, user term J = {b.objective:.6f}")

logs = {}
for label, costs in (("free orientation", ()), ("bearing term", (builtin,))):
    log = rm.simulate(rm.paper_scenario(duration=duration, extra_costs=costs), "distance")
    logs[label] = log
    m = log.metrics()
    print(f"{label:>16}: conv {m['conv_time_s']:.2f} s, energy {m['energy']:.1f}, "
          f"orientation error {metrics.orientation_error_deg(log):.1f} deg")

fig = plotting.trajectories_figure(list(logs.values()), list(logs))
