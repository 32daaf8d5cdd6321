"""
Distributed distance MPC: each follower solves its own share
=============================================================

The paper's MPC is one central solve. Here each follower owns its inputs and solves a local MPC
with its share of the edge terms, coordinating with its neighbours by messages: consensus ADMM
until the rounds converge, and Gauss-Seidel best responses with only three rounds per sample and
lossy, late links. The converged fleet plans what the centralized SCP plans from the same warm
start (the logged gap of J); three rounds cost a little convergence.

The same runs with one OS process per follower over Zenoh::

    relaxmpc simulate --strategy distributed-distance --coordination admm --transport zenoh
"""

import os

import numpy as np

import relaxmpc as rm
from relaxmpc import plotting

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
scenario = rm.paper_scenario(duration=1.5 if QUICK else 3.0, solve_mode="warm-start")

central = rm.simulate(scenario, "distance")
admm = rm.simulate(scenario.with_(strategy="distributed-distance",
                                  distributed=rm.DistributedSettings(coordination="admm")))
lossy = rm.simulate(scenario.with_(strategy="distributed-distance",
                                   distributed=rm.DistributedSettings(coordination="gauss-seidel", rounds=3,
                                                                      delay_samples=1, loss_probability=0.2)))

for name, log in (("centralized", central), ("ADMM, converged", admm), ("Gauss-Seidel, 3 rounds, lossy", lossy)):
    m = log.metrics()
    extra = ""
    if "distributed_mean_rounds" in m:
        extra = (f", {m['distributed_mean_rounds']:.1f} rounds and {m['distributed_messages_per_sample']:.0f} "
                 f"messages per sample, J gap median {m['distributed_j_gap_median']:.1e}")
    print(f"{name:>30}: conv {m['conv_time_s']:.2f} s, energy {m['energy']:.2f}{extra}")

missed = [e for r in lossy.solver for e in r["distributed"]["events"]]
print(f"the lossy run logged {len(missed)} missed messages, e.g. {missed[0]!r}")
gaps = np.abs([r["distributed"]["j_gap"] for r in admm.solver])
print(f"ADMM: {np.mean(gaps <= 1e-4):.0%} of the samples within 1e-4 of the centralized J")

fig = plotting.error_figure([central, admm, lossy], ["centralized", "ADMM, converged",
                                                     "Gauss-Seidel, 3 rounds, delay 1, loss 0.2"])
