"""The memory model of relaxmpc.solvers.memory against measurement: one solve per process (after
a warm-up on a small problem), its peak resident and virtual memory added, beside the estimate.

    python benchmarks/memory/run.py                 # every case below
    python benchmarks/memory/run.py centroid 300 20 4 qp [route]
"""
import json
import resource
import subprocess
import sys

CASES = [("centroid", 300, 20, 4, "qp"), ("centroid", 500, 20, 4, "qp"), ("centroid", 150, 20, 4, "qp", "piqp"),
         ("centroid", 150, 20, 4, "qp", "clarabel"), ("grid", 300, 40, 8, "scp"), ("complete", 80, 20, 4, "scp"),
         ("grid", 40, 20, 4, "ipopt"), ("complete", 15, 20, 4, "ipopt"), ("grid", 30, 30, 6, "slsqp")]


def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024


def measure(kind, N, Np, Nc, method, route=None):
    import numpy as np

    import relaxmpc as rm
    from relaxmpc.solvers import METHODS, memory
    from relaxmpc.studies.transient import grid_formation

    rm.set_limits(max_memory_gb=1000, max_variables=10**7)
    cls = rm.CentroidMPC if kind == "centroid" else rm.DistanceMPC

    def make(n, Np, Nc):
        f = grid_formation(n)
        if kind == "complete":
            f = rm.Formation.from_positions(f.positions, edges=[(i, j) for i in range(n) for j in range(i + 1, n)])
        pos = f.positions + np.random.default_rng(0).uniform(-0.3, 0.3, f.positions.shape)
        return cls.from_formation(f, positions=pos - pos[0], previous_inputs=np.tile([2.0, 0.0], (n, 1)),
                                  leader_inputs=np.tile([2.0, 0.0], (Np, 1)), prediction_horizon=Np,
                                  control_horizon=Nc)

    rm.solve(make(4, 20, 4), method, backend=route)
    rss, vm = _status("VmRSS"), _status("VmPeak")
    problem = make(N, Np, Nc)
    entry = METHODS[method]
    family = memory.family_of(entry, route or ("block" if entry.uses_backend else None))
    estimate = memory.estimated_bytes(problem, family)
    result = rm.solve(problem, method, backend=route)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {"kind": kind, "N": N, "Np": Np, "Nc": Nc, "method": method, "route": route or "", "family": family,
            "status": result.status, "rss_added_mb": round((peak - rss) / 2**20, 1),
            "vm_added_mb": round((_status("VmPeak") - vm) / 2**20, 1), "estimate_mb": round(estimate / 2**20, 1)}


if __name__ == "__main__":
    if len(sys.argv) > 1:
        kind, N, Np, Nc, method, *route = sys.argv[1:]
        print(json.dumps(measure(kind, int(N), int(Np), int(Nc), method, *route)))
    else:
        for case in CASES:
            out = subprocess.run([sys.executable, __file__, *map(str, case)], capture_output=True, text=True)
            print(out.stdout.strip() or out.stderr.strip().splitlines()[-1], flush=True)
