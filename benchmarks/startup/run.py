"""Start-up times of a fresh install, measured in fresh processes (wall and CPU seconds), written
to ``startup.md`` beside this script:

- ``import relaxmpc`` and ``relaxmpc --help``;
- the first ``relaxmpc solve`` on a machine where the kernels are not compiled (an empty kernel
  cache): it runs them interpreted and compiles them in the background;
- the background compile itself (until its mark is gone), and a foreground compile
  (``RELAXMPC_JIT=compile``) for comparison;
- a later ``relaxmpc solve`` (the kernels loaded from the cache).

    python benchmarks/startup/run.py
"""
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).parent


def timed(cmd, env, repeats=1):
    best = None
    for _ in range(repeats):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        start = time.perf_counter()
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if done.returncode != 0:
            raise SystemExit(f"{cmd} failed: {done.stderr[-500:]}")
        if best is None or wall < best[0]:
            best = (wall, cpu, done)
    return best


def main() -> None:
    from relaxmpc.instances import save_instance
    from relaxmpc.paper import paper_problem

    work = Path(tempfile.mkdtemp(prefix="relaxmpc-startup-"))
    instance = work / "paper.json"
    save_instance(paper_problem("distance"), instance)
    exe = [sys.executable, "-m", "relaxmpc.cli"]
    rows = []
    base = {k: v for k, v in os.environ.items() if k != "RELAXMPC_JIT"}
    env = {**base, "RELAXMPC_CACHE_DIR": str(work / "cache-a")}
    wall, cpu, _ = timed([sys.executable, "-c", "import relaxmpc"], env, repeats=5)
    rows.append(("import relaxmpc", wall, cpu, "≤ 0.5 s"))
    wall, cpu, _ = timed(exe + ["--help"], env, repeats=5)
    rows.append(("relaxmpc --help", wall, cpu, "≤ 0.5 s"))
    wall, cpu, done = timed(exe + ["solve", str(instance)], env)
    rows.append(("first relaxmpc solve (kernels not compiled)", wall, cpu, "≤ 15 s"))
    start = time.perf_counter()
    marks = list((work / "cache-a").glob("*/scp.compiling"))
    while marks and any(m.exists() for m in marks):
        time.sleep(0.5)
    rows.append(("background compile (until cached)", time.perf_counter() - start, float("nan"), ""))
    wall, cpu, _ = timed(exe + ["solve", str(instance)], env, repeats=3)
    rows.append(("later relaxmpc solve", wall, cpu, "≤ 1 s"))
    env_b = {**base, "RELAXMPC_CACHE_DIR": str(work / "cache-b"), "RELAXMPC_JIT": "compile"}
    wall, cpu, _ = timed(exe + ["solve", str(instance)], env_b)
    rows.append(("first solve with RELAXMPC_JIT=compile (foreground compile)", wall, cpu, ""))
    import platform

    lines = [f"# Start-up ({platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()})", "",
             "Fresh processes; best of 5 (import, --help) or 3 (later solve) runs; CPU is the child's user + "
             "system time. The first solve ran with an empty kernel cache.", "",
             "| what | wall s | CPU s | target |", "|---|---|---|---|"]
    lines += [f"| {name} | {w:.2f} | {c:.2f} | {t} |" for name, w, c, t in rows]
    first = done.stderr.strip().splitlines()
    lines += ["", "What the first solve printed on stderr:", "", "```", *first, "```"]
    (HERE / "startup.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
