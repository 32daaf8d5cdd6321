"""Compile and cache the SCP kernels ahead of use: ``python -m relaxmpc.warmup``.

Solves one small problem of each kind the kernels serve (the paper's distance problem and each
built-in extension: orientation term, minimum distance, bearing cone, user least-squares and pair
terms, unicycle model, drift; the centroid QP), so that every kernel and signature they use is compiled into the
cache, then marks this version compiled. ``relaxmpc solve`` starts it in the background the first
time; a Docker image or a cluster's set-up script can run it once before the workers start.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings


def warm_up() -> int:
    """Run the solves of the module docstring; returns how many ran."""
    os.environ.setdefault("RELAXMPC_JIT", "compile")
    import relaxmpc as rm
    from relaxmpc.kernels import jit
    from relaxmpc.paper import paper_problem
    from relaxmpc.studies.extended import EXTENSIONS, extend

    if jit.interpreted():
        raise RuntimeError("the kernels run interpreted in this process (RELAXMPC_JIT=off)")
    count = 0
    base = paper_problem("distance")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in ("paper",) + tuple(EXTENSIONS):
            problem = extend(base, name)
            for method in ("scp-local", "scp"):
                rm.solve(problem, method=method)
                count += 1
        rm.solve(paper_problem("centroid"))
        count += 1
    jit.mark_compiled("scp")
    return count


def main(argv: list[str] | None = None) -> int:
    """The ``python -m relaxmpc.warmup`` command (``--mark FILE``: remove FILE when done)."""
    parser = argparse.ArgumentParser(prog="python -m relaxmpc.warmup", description=__doc__.splitlines()[0])
    parser.add_argument("--mark", default=None, help="a file to remove when done (the 'compiling' mark)")
    args = parser.parse_args(argv)
    try:
        count = warm_up()
    finally:
        if args.mark:
            try:
                os.unlink(args.mark)
            except OSError:
                pass
    print(f"relaxmpc: kernels compiled and cached ({count} solves)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
