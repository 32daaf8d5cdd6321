"""The ``relaxmpc`` command line: a thin layer over the library.

Bad input exits with code 2 and one line on stderr; an internal failure exits with 1 and a
one-line hint; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from .errors import InvalidInputError, RelaxmpcError, SolverNotFoundError


class UsageError(Exception):
    """A command-line usage error (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage block
        raise UsageError(f"{self.prog}: {message}")


def _finite(value: float):
    return value if isinstance(value, (int, str, bool)) or value is None or math.isfinite(value) else None


def _jsonable(d: dict) -> dict:
    return {k: (_finite(v) if isinstance(v, float) else v) for k, v in d.items()}


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text!r}")
    return value


def _check_relaxation(name: str) -> None:
    from .relaxations import RELAXATIONS

    if name not in RELAXATIONS:
        raise InvalidInputError("--bounds", f"unknown relaxation {name!r}; available: {', '.join(RELAXATIONS)}")


# ---------------------------------------------------------------------------- commands
def cmd_simulate(args) -> int:
    from .instances import atomic_write_text
    from .sim import paper_scenario, simulate

    if args.scenario != "paper":
        raise InvalidInputError("--scenario", f"unknown scenario {args.scenario!r}; available: paper")
    scenario = paper_scenario(v_lim=args.v_lim)
    log = simulate(scenario, args.strategy, method=args.method, backend=args.backend,
                   progress=not args.json and sys.stderr.isatty())
    metrics = log.metrics()
    if args.bounds and not args.out:
        raise InvalidInputError("--bounds", "needs --out DIR for bounds.csv and bounds.png")
    if args.out:
        out = Path(args.out)
        atomic_write_text(out / "log.csv", log.to_csv())
        atomic_write_text(out / "metrics.json", json.dumps(_jsonable(metrics), indent=1) + "\n")
    if args.bounds:
        from . import plotting
        from .relaxations import bounds_along, bounds_figure

        _check_relaxation(args.bounds)
        rows = bounds_along(log, args.bound_every, args.bounds)
        header = list(rows[0])
        atomic_write_text(out / "bounds.csv", "\n".join([",".join(header)] + [",".join(str(r[h]) for h in header)
                                                                              for r in rows]) + "\n")
        plotting.save_png(bounds_figure(rows, f"{args.strategy}, v_lim = {args.v_lim:g} m/s, {args.bounds}"),
                          out / "bounds.png")
    if args.json:
        print(json.dumps(_jsonable(metrics)))
    else:
        for key, value in metrics.items():
            print(f"{key:>24}: {value}")
    return 0


def cmd_solve(args) -> int:
    from .instances import load_instance, result_to_dict
    from .solvers import solve

    problem = load_instance(args.file, require_rigid=args.require_rigid)
    result = solve(problem, method=args.method, backend=args.backend)
    data = result_to_dict(result)
    if args.json:
        print(json.dumps(data))
    else:
        print(f"status {data['status']}  J = {data['objective']:.10g}  iterations {data['iterations']}"
              f"  solve time {1e3 * data['solve_time_s']:.2f} ms  ({data['method']}/{data['solver']})")
    return 0


def cmd_reproduce(args) -> int:
    from .experiments import reproduce

    reproduce(Path(args.out), workers=args.workers, progress=True)
    print(f"wrote {args.out}/ (index: {args.out}/README.md)")
    return 0


def cmd_instances(args) -> int:
    from .instance_sets import generate

    rows = generate(Path(args.out), seed=args.seed, every=args.every, random_starts=args.random_starts,
                    cold=args.cold, progress=True)
    print(f"wrote {len(rows)} instances and manifest.csv to {args.out}/")
    return 0


def cmd_compare(args) -> int:
    from .compare import compare, parse_methods, summary_table

    if args.bounds:
        _check_relaxation(args.bounds)
    rows = compare(Path(args.instances), Path(args.out), parse_methods(args.methods), progress=True,
                   limit=args.limit, bounds=args.bounds)
    for t in summary_table(rows):
        print(f"{t['method']:>11} {t['backend']:>15}  reached best {t['reached_best']:6.1%}  "
              f"median gap {t['median_gap']:.1e}  time {t['sgm_time_ms']:7.2f} ms  "
              f"iterations {t['median_iterations']:.0f}")
    print(f"wrote {args.out}/results.csv, summary.md, profile.png, convergence.png")
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench, simulation_timing, write_bench

    try:
        sizes = tuple(int(v) for v in args.sizes.split(","))
    except ValueError:
        raise InvalidInputError("--sizes", f"must be a comma list of integers, got {args.sizes!r}") from None
    if any(n < 3 for n in sizes):
        raise InvalidInputError("--sizes", "fleet sizes must be at least 3")
    rows = run_bench(sizes, progress=True)
    print(write_bench(rows, simulation_timing(), Path(args.out)), end="")
    print(f"wrote {args.out}/bench.csv, bench.txt, scaling.png")
    return 0


def cmd_sweep(args) -> int:
    from .sweep import load_config, run_sweep

    config = load_config(args.config)
    rows = run_sweep(config, Path(args.out), workers=args.workers, scheduler=args.scheduler, progress=True)
    print(f"{len(rows)} cases in {args.out}/results.csv")
    return 0


def cmd_sweep_report(args) -> int:
    from .sweep_report import report

    print(report(args.dir), end="")
    return 0


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="relaxmpc", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("simulate", help="run a closed-loop scenario and print its metrics")
    p.add_argument("--scenario", default="paper")
    p.add_argument("--strategy", choices=["distance", "centroid"], default="distance")
    p.add_argument("--v-lim", type=_positive_float, default=5.0, help="input limit (m/s)")
    p.add_argument("--method", default=None)
    p.add_argument("--backend", default=None)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", default=None, help="write log.csv and metrics.json here")
    p.add_argument("--bounds", default=None, help="also bound the distance MPC every --bound-every samples")
    p.add_argument("--bound-every", type=_positive_int, default=10)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("solve", help="solve one relaxmpc-instance/1 file")
    p.add_argument("file")
    p.add_argument("--method", default=None)
    p.add_argument("--backend", default=None)
    p.add_argument("--json", action="store_true", help="print a relaxmpc-result/1 object")
    p.add_argument("--require-rigid", action="store_true", help="a non-rigid formation graph is an error")
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("instances", help="instance sets for solver comparisons")
    isub = p.add_subparsers(dest="action", parser_class=_Parser, required=True)
    g = isub.add_parser("generate", help="write seeded instance files and a manifest")
    g.add_argument("--out", required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--every", type=_positive_int, default=25, help="sample every k-th closed-loop step")
    g.add_argument("--random-starts", type=int, default=2, help="random initial placements per fleet size")
    g.add_argument("--cold", type=int, default=24, help="cold random problems per fleet size")
    g.set_defaults(func=cmd_instances)

    p = sub.add_parser("compare", help="run methods on an instance set against an IPOPT reference")
    p.add_argument("--instances", required=True)
    p.add_argument("--methods", default=None, help="comma list of method[:backend] (default: all)")
    p.add_argument("--out", required=True)
    p.add_argument("--limit", type=_positive_int, default=None, help="only the first K instances")
    p.add_argument("--bounds", default=None, help="add lower bounds and certified gaps (shor, shor-rlt, moment2)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("bench", help="time every method on closed-loop instances of several fleet sizes")
    p.add_argument("--sizes", default="3,5,10,20,50")
    p.add_argument("--out", default="bench")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("sweep", help="run a Monte Carlo sweep (TOML) on a local pool or a Dask cluster")
    p.add_argument("config")
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=_positive_int, default=None, help="local processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("sweep-report", help="summary tables and figures of a sweep")
    p.add_argument("dir")
    p.set_defaults(func=cmd_sweep_report)

    p = sub.add_parser("reproduce", help="regenerate the paper's tables and figures")
    p.add_argument("--out", default="paper_figs")
    p.add_argument("--workers", type=_positive_int, default=None, help="processes (default: all cores)")
    p.set_defaults(func=cmd_reproduce)
    return parser


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"relaxmpc: warning: {' '.join(str(message).split())}\n"


def main(argv: list[str] | None = None) -> int:
    import warnings

    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    if not debug:
        warnings.formatwarning = _one_line_warning
    try:
        args = build_parser().parse_args(argv)
        if args.command is None:
            raise UsageError("relaxmpc: a command is required (simulate, solve, reproduce, ...)")
        return int(args.func(args) or 0)
    except (UsageError, InvalidInputError, SolverNotFoundError) as exc:
        if debug:
            raise
        msg = str(exc) if isinstance(exc, UsageError) else f"relaxmpc: error: {exc}"
        print(" ".join(msg.split()), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("relaxmpc: interrupted", file=sys.stderr)
        return 130
    except (RelaxmpcError, Exception) as exc:  # noqa: B014 (internal failure: one-line hint)
        if debug:
            raise
        print(f"relaxmpc: internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
