"""
A new method, compared with IPOPT from the command line
========================================================

A method is a function ``(problem, request) -> SolveResult`` registered with
:func:`relaxmpc.register_method`, with a settings dataclass and the
:class:`relaxmpc.Capabilities` it honours (``relaxmpc.solve`` refuses the rest). Written in a
plug-in module (``examples/plugins/trust_constr.py``), it reaches every command through
``--plugin``: here ``relaxmpc compare`` runs it beside IPOPT on a generated instance set.
"""

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import relaxmpc as rm

QUICK = os.environ.get("RELAXMPC_EXAMPLES_QUICK") == "1"
plugin = Path(__file__).resolve().parent / "plugins" / "trust_constr.py" if "__file__" in globals() else \
    Path("plugins/trust_constr.py").resolve()
work = Path(tempfile.mkdtemp(prefix="relaxmpc-example-"))


def relaxmpc(*args):
    """Run the command line in a fresh process (as a user would)."""
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", *args], capture_output=True, text=True)
    print(done.stdout.strip())
    if done.returncode:
        print(done.stderr.strip())
    return done.returncode


relaxmpc("instances", "generate", "--out", str(work / "inst"), "--every", "100", "--random-starts", "0",
         "--cold", "1" if QUICK else "4")
code = relaxmpc("compare", "--plugin", str(plugin), "--instances", str(work / "inst"), "--out", str(work / "cmp"),
                "--methods", "trust-constr,scp-local,ipopt", "--limit", "3" if QUICK else "12")
print((work / "cmp" / "summary.md").read_text().split("## Reached")[0])

# the comparison's performance profile (written by `relaxmpc compare`)
import matplotlib.pyplot as plt  # noqa: E402

fig, ax = plt.subplots(figsize=(6.4, 4.0))
ax.imshow(plt.imread(work / "cmp" / "profile.png"))
ax.set_axis_off()

# the same method from Python, and its capabilities at work
import importlib.util  # noqa: E402

spec = importlib.util.spec_from_file_location("trust_constr", plugin)
spec.loader.exec_module(importlib.util.module_from_spec(spec))
problem = rm.sim.initial_problem(rm.paper_scenario())
print("trust-constr on the paper's first problem:", round(rm.solve(problem, method="trust-constr").objective, 4))
try:
    rm.solve(problem.with_constraints(rm.MinimumDistance(1.0)), method="trust-constr")
except rm.UnsupportedProblemError as exc:
    print("refused:", exc)
