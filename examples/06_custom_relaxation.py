"""
A new relaxation: a cheaper lower bound from a shorter horizon
==============================================================

Every term of J is non-negative, and the constraints act on the Nc control steps only, so the
problem truncated to a horizon K >= Nc has the same feasible set and a smaller objective: any
lower bound on it bounds the full problem. Registered with :func:`relaxmpc.register_relaxation`,
it is available to :func:`relaxmpc.bound`, ``relaxmpc compare --bounds``, ``simulate --bounds``
and ``scp-relaxed``. On the paper's first problem the truncated bound is looser than the full
Shor-RLT bound (38.8 against 48.0 for J* = 49.0153) and is not certified: Clarabel stops with a
relative duality gap of 4.8e-7, above the 1e-7 the certificate asks for. A valid bound that
certifies nothing is still a bound; the certificate rule says how much to trust it.
"""

import dataclasses

import numpy as np

import relaxmpc as rm


def truncated_shor(problem, solver):
    K = max(problem.control_horizon, problem.prediction_horizon // 2)
    short = dataclasses.replace(problem, prediction_horizon=K, leader_inputs=problem.leader_inputs[:K])
    result = rm.bound(short, "shor-rlt", solver)
    return dataclasses.replace(result, relaxation="shor-truncated")  # its candidate is feasible for both


rm.register_relaxation("shor-truncated", truncated_shor, rm.RELAXATIONS["shor-rlt"].capabilities,
                       "Shor-RLT on the first half of the horizon (a valid, cheaper bound)", replace=True)

problem = rm.sim.initial_problem(rm.paper_scenario())
best = rm.solve(problem)  # three starts: the best known value 49.0153
bounds = {}
for name in ("shor", "shor-rlt", "shor-truncated"):
    b = bounds[name] = rm.bound(problem, name)
    print(f"{name:>15}: lower bound {b.lower_bound:8.4f} (certified {b.certified}, {b.solve_time:.2f} s), "
          f"gap to J* {b.certified_gap(best.objective):.2%}")

import matplotlib.pyplot as plt  # noqa: E402

fig, ax = plt.subplots(figsize=(6.0, 3.2), constrained_layout=True)
ax.barh(list(bounds), [b.lower_bound for b in bounds.values()],
        color=["tab:green" if b.certified else "tab:gray" for b in bounds.values()])
ax.axvline(best.objective, color="tab:blue", ls="--", label=f"best J = {best.objective:.4f}")
ax.set_xlabel("lower bound on J (green: certified)")
ax.legend(loc="lower right")
assert rm.bound(problem, "shor-truncated").lower_bound <= best.objective + 1e-9
print("scp-relaxed from it:", round(rm.solve(problem, method="scp-relaxed", relaxation="shor-truncated").objective, 4))
print("registered:", rm.RELAXATIONS.names())
_ = np  # numpy is used by users extending this example
