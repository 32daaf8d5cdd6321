"""The ``relaxmpc`` command line: a thin layer over the library.

Exit codes: 0 success; 2 bad input (one line on stderr naming the field); 1 internal failure (one
line with a hint; ``--debug`` shows tracebacks); 130 interrupted (Ctrl-C: finished work is kept).
``--plugin MODULE`` (repeatable, on any command) and the ``relaxmpc.plugins`` entry points load
user code first, so user methods, relaxations, paths and strategies are available to every command.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .errors import InvalidInputError, RelaxmpcError, SolverNotFoundError, UnsupportedProblemError


class UsageError(Exception):
    """A command-line usage error (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage block
        raise UsageError(f"{self.prog}: {message}")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive and finite, got {text!r}")
    return value


def _unit_interval(text: str, closed: bool) -> float:
    """A number in [0, 1] (``closed``) or [0, 1)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (0 <= value <= 1 if closed else 0 <= value < 1):
        raise argparse.ArgumentTypeError(f"must be in [0, 1{']' if closed else ')'}, got {text!r}")
    return value


def _fraction(text: str) -> float:
    return _unit_interval(text, closed=True)


def _rounds(text: str):
    if text == "converged":
        return text
    try:
        return _positive_int(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"must be a positive integer or 'converged', got {text!r}") from None


def _integer_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"must be at least {low}, got {text!r}")
    return value


def _count(text: str) -> int:
    return _integer_at_least(text, 0)


def _probability(text: str) -> float:
    return _unit_interval(text, closed=False)


DISTRIBUTED_FLAGS = {"coordination": "--coordination", "transport": "--transport", "rounds": "--rounds",
                     "delay_samples": "--delay-samples", "loss_probability": "--loss-probability"}


def _distributed(args, scenario, strategy):
    """The scenario with the distributed flags applied (they need the distributed strategy)."""
    import dataclasses

    from .distributed import DistributedSettings

    given = {k: getattr(args, k) for k in DISTRIBUTED_FLAGS if getattr(args, k) is not None}
    if not given:
        return scenario
    if strategy != "distributed-distance":
        flag = DISTRIBUTED_FLAGS[next(iter(given))]
        raise InvalidInputError(flag, "needs --strategy distributed-distance")
    return scenario.with_(distributed=dataclasses.replace(scenario.distributed or DistributedSettings(), **given))


def _positive_int(text: str) -> int:
    return _integer_at_least(text, 1)


def _check_method(name: str | None, field: str = "--method") -> None:
    from .solvers import METHODS

    if name is not None:
        METHODS.lookup(name, field)


def _check_backend(name: str | None, field: str = "--backend") -> None:
    from .qp import ROUTES

    if name is not None:
        ROUTES.lookup(name, field)


def _check_relaxation(name: str | None) -> None:
    from .relaxations import RELAXATIONS

    if name is not None:
        RELAXATIONS.lookup(name, "--bounds")


def _print_json(data) -> None:
    from .io import dumps

    print(dumps(data))


# ---------------------------------------------------------------------------- commands
def cmd_simulate(args) -> int:
    from .io import atomic_write_text, dumps, output_folder
    from .sim import load_scenario, paper_scenario, simulate

    _check_method(args.method)
    _check_backend(args.backend)
    _check_relaxation(args.bounds)
    if args.bounds and not args.out:
        raise InvalidInputError("--bounds", "needs --out DIR for bounds.csv and bounds.png")
    out = output_folder(args.out) if args.out else None
    if args.scenario == "paper":
        scenario = paper_scenario(v_lim=args.v_lim or 5.0)
    else:
        scenario = load_scenario(args.scenario)
        if args.v_lim:
            scenario = scenario.with_(v_lim=args.v_lim)
    strategy = args.strategy or scenario.strategy
    scenario = _distributed(args, scenario, strategy)
    from .interrupt import hard_interrupt

    with hard_interrupt():  # Ctrl-C ends the run at once (exit 130); its files are written after it
        log = simulate(scenario, strategy, method=args.method, backend=args.backend,
                       progress=not args.json and sys.stderr.isatty())
    metrics = log.metrics()
    if out is not None:
        atomic_write_text(out / "log.csv", log.to_csv())
        atomic_write_text(out / "metrics.json", dumps(metrics, indent=1) + "\n")
    if args.bounds:
        from .relaxations.along import bounds_along, bounds_figure
        from .results import write_table
        from .studies import plotting

        rows = bounds_along(log, args.bound_every, args.bounds)
        write_table(out / "bounds.csv", rows, list(rows[0]))
        plotting.save_png(bounds_figure(rows, f"{strategy}, v_lim = {scenario.v_lim:g} m/s, {args.bounds}"),
                          out / "bounds.png")
    if args.json:
        _print_json(metrics)
    else:
        for key, value in metrics.items():
            print(f"{key:>24}: {value}")
    return 0


def cmd_solve(args) -> int:
    from .kernels import jit

    jit.prefer_background_compile()  # one solve: never wait a minute for a compile
    from .instances import load_instance, result_to_dict
    from .solvers import solve

    _check_method(args.method)
    _check_backend(args.backend)
    problem = load_instance(args.file, require_rigid=args.require_rigid)
    options = {} if args.time_limit is None else {"time_limit": args.time_limit}
    from .interrupt import hard_interrupt

    with hard_interrupt():  # Ctrl-C ends a compiled or native solve at once (exit 130)
        result = solve(problem, method=args.method, backend=args.backend, **options)
    data = result_to_dict(result)
    if args.json:
        _print_json(data)
    else:
        print(f"status {data['status']}  J = {data['objective']:.10g}  iterations {data['iterations']}"
              f"  solve time {1e3 * data['solve_time_s']:.3f} ms  wall time {1e3 * data['wall_time_s']:.3f} ms"
              f"  ({data['method']}/{data['solver']})")
    return 0


def cmd_reproduce(args) -> int:
    from .paper import reproduce

    reproduce(Path(args.out), workers=args.workers, progress=True, certify=args.certify)
    print(f"wrote {args.out}/ (index: {args.out}/README.md)")
    return 0


def cmd_instances(args) -> int:
    from .studies.instance_sets import generate

    rows = generate(Path(args.out), seed=args.seed, every=args.every, random_starts=args.random_starts,
                    cold=args.cold, progress=sys.stderr.isatty(), family=args.family, sizes=_sizes(args.sizes))
    print(f"wrote {len(rows)} instances and manifest.csv to {args.out}/")
    return 0


def _sizes(text: str | None):
    if text is None:
        return None
    try:
        sizes = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise InvalidInputError("--sizes", f"must be a comma list of integers, got {text!r}") from None
    if any(n < 3 for n in sizes):
        raise InvalidInputError("--sizes", "fleet sizes must be at least 3")
    from .limits import LIMITS

    if any(n > LIMITS.max_robots for n in sizes):
        raise InvalidInputError("--sizes", f"fleet sizes must be at most {LIMITS.max_robots} (max_robots)")
    return sizes


def cmd_compare(args) -> int:
    from .studies.compare import compare, default_entries, parse_methods, refused, skipped, summary_table

    # no --methods: the default set, where a method that refuses an instance is left out and listed
    entries = parse_methods(args.methods) if args.methods else None
    _check_relaxation(args.bounds)
    rows = compare(Path(args.instances), Path(args.out), entries, progress=sys.stderr.isatty(), limit=args.limit,
                   bounds=args.bounds)
    entries = entries or default_entries()
    for t in summary_table(rows):
        print(f"{t['method']:>14} {t['backend']:>15}  reached best {t['reached_best']:6.1%}  "
              f"median gap {t['median_gap']:.1e}  time {t['sgm_time_ms']:7.2f} ms  "
              f"iterations {t['median_iterations']:.0f}")
    for r in refused(args.out):
        print(f"left out {r['entry']}: {' '.join(r['reason'].split())[:160]}")
    print(f"wrote {args.out}/results.csv, summary.md, profile.png, convergence.png")
    bad = [s for s in skipped(args.out) if s["field"] not in {e.label for e in entries}]
    if bad:
        first = bad[0]
        raise InvalidInputError("--instances", f"skipped {len(bad)} bad instance(s), first {first['file']} "
                                               f"({first['field']}: {first['error']}); see {args.out}/skipped.csv")
    return 0


def cmd_bench(args) -> int:
    from .studies.bench import run_bench, simulation_timing, write_bench

    sizes = _sizes(args.sizes)
    if args.family == "extended":
        from .studies.extended import run_extended_bench, write_extended_bench

        if args.methods:
            raise InvalidInputError("--methods", "the extended family times scp-local, scp and raw IPOPT only")
        rows = run_extended_bench(sizes, progress=True)
        print(write_extended_bench(rows, Path(args.out)), end="")
        print(f"wrote {args.out}/bench.csv, bench.md")
        return 0
    methods = None
    if args.methods:
        from .studies.compare import parse_methods

        methods = parse_methods(args.methods)
    rows = run_bench(sizes, progress=sys.stderr.isatty(), family=args.family, extra=methods)
    print(write_bench(rows, simulation_timing() if args.family == "steady" else {}, Path(args.out),
                      family=args.family), end="")
    print(f"wrote {args.out}/bench.csv, bench.txt, scaling.png")
    return 0


def cmd_sweep(args) -> int:
    from .studies.sweep import load_config, run_sweep

    config = load_config(args.config, plugins=list(args.global_plugin) + list(getattr(args, "plugin", [])))
    security = None
    if args.tls_ca_file or args.tls_cert or args.tls_key:
        for flag, value in (("--tls-ca-file", args.tls_ca_file), ("--tls-cert", args.tls_cert),
                            ("--tls-key", args.tls_key)):
            if value is not None and not Path(value).is_file():
                raise InvalidInputError(flag, f"no such file {value!r}")
        from distributed.security import Security

        security = Security(tls_ca_file=args.tls_ca_file, tls_client_cert=args.tls_cert, tls_client_key=args.tls_key,
                            require_encryption=True)
    given = {k: v for k, v in (("worker_timeout", args.worker_timeout), ("verify_fraction", args.verify_fraction))
             if v is not None}  # the defaults are run_sweep's
    rows = run_sweep(config, Path(args.out), workers=args.workers, scheduler=args.scheduler,
                     progress=sys.stderr.isatty(), security=security, **given)
    print(f"{len(rows)} cases in {args.out}/results.csv")
    return 0


def cmd_sweep_report(args) -> int:
    from .studies.sweep_report import report

    print(report(args.dir), end="")
    return 0


# ---------------------------------------------------------------------------- parser
def _plugin_option(p, dest: str = "plugin") -> None:
    p.add_argument("--plugin", action="append", default=[], metavar="MODULE", dest=dest,
                   help="import user code that registers methods, relaxations, paths, ... (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="relaxmpc", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    _plugin_option(parser, "global_plugin")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    p = sub.add_parser("simulate", help="run a closed-loop scenario and print its metrics",
                       epilog="example: relaxmpc simulate --strategy distance --v-lim 2.3 --json")
    p.add_argument("--scenario", default="paper", help="'paper' or a scenario TOML file")
    p.add_argument("--strategy", default=None, help="distance, centroid, absolute, or a registered strategy")
    p.add_argument("--v-lim", type=_positive_float, default=None, help="input limit (m/s)")
    p.add_argument("--method", default=None, help="the MPC's solve method (default: the strategy's, "
                                                  "scp for distance, qp for centroid); see relaxmpc.METHODS")
    p.add_argument("--backend", default=None, help="the QP route of SCP and qp (default: the fastest that "
                                                   "accepts the problem); see relaxmpc.qp.ROUTES")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", default=None, help="write log.csv and metrics.json here")
    p.add_argument("--bounds", default=None, help="also bound the distance MPC every --bound-every samples")
    p.add_argument("--bound-every", type=_positive_int, default=10, metavar="K",
                   help="samples between two bounds with --bounds (default 10)")
    from .distributed.settings import COORDINATIONS, TRANSPORTS

    g = p.add_argument_group("distributed MPC (--strategy distributed-distance; defaults: the scenario's "
                             "[distributed] table, else admm, inproc, rounds until converged)")
    g.add_argument("--coordination", choices=COORDINATIONS, default=None, help="how the followers coordinate")
    g.add_argument("--transport", choices=TRANSPORTS, default=None,
                   help="inproc, or zenoh: one OS process per follower")
    g.add_argument("--rounds", type=_rounds, default=None, help="rounds per sample: a count or 'converged'")
    g.add_argument("--delay-samples", type=_count, default=None, help="robot-to-robot messages this many samples late")
    g.add_argument("--loss-probability", type=_probability, default=None,
                   help="each robot-to-robot message lost with this probability (seeded)")
    _plugin_option(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("solve", help="solve one relaxmpc-instance/1 file",
                       epilog="example: relaxmpc solve inst/0001.json --method scp-local --json")
    p.add_argument("file", help="a relaxmpc-instance/1 JSON file (relaxmpc instances generate writes them)")
    p.add_argument("--method", default=None, help="a registered method (default scp for distance problems, "
                                                  "qp for centroid problems)")
    p.add_argument("--backend", default=None, help="the QP route (default: the fastest that accepts the problem)")
    p.add_argument("--time-limit", type=_positive_float, default=None, help="seconds (iterative methods)")
    p.add_argument("--json", action="store_true", help="print a relaxmpc-result/1 object")
    p.add_argument("--require-rigid", action="store_true", help="a non-rigid formation graph is an error")
    _plugin_option(p)
    p.set_defaults(func=cmd_solve)

    p = sub.add_parser("instances", help="instance sets for solver comparisons",
                       epilog="example: relaxmpc instances generate --out inst")
    isub = p.add_subparsers(dest="action", parser_class=_Parser, required=True, help="what to do: generate")
    g = isub.add_parser("generate", help="write seeded instance files and a manifest",
                        epilog="example: relaxmpc instances generate --out inst --family transient --sizes 3,20")
    g.add_argument("--out", required=True, help="the folder of the instance files and manifest.csv")
    g.add_argument("--family", choices=["steady", "transient"], default="steady",
                   help="closed-loop states of the paper scenarios, or hard transient states of large fleets")
    g.add_argument("--sizes", default=None, help="fleet sizes of the transient family (default 3,...,200)")
    g.add_argument("--seed", type=int, default=0, help="the seed of every random choice (default 0)")
    g.add_argument("--every", type=_positive_int, default=25, help="sample every k-th closed-loop step")
    g.add_argument("--random-starts", type=int, default=2, help="random initial placements per fleet size")
    g.add_argument("--cold", type=int, default=24, help="cold random problems per fleet size")
    _plugin_option(g)
    g.set_defaults(func=cmd_instances)

    p = sub.add_parser("compare", help="run methods on an instance set against an IPOPT reference",
                       epilog="example: relaxmpc compare --instances inst --out cmp --methods scp,scp-local,ipopt")
    p.add_argument("--instances", required=True, help="a folder of instance files (with a manifest.csv)")
    p.add_argument("--methods", default=None, help="comma list of method[:backend] (default: every registered "
                                                   "method that accepts the instances; the skipped ones are "
                                                   "printed)")
    p.add_argument("--out", required=True, help="the folder of results.csv, summary.md and the figures (resumed)")
    p.add_argument("--limit", type=_positive_int, default=None, help="only the first K instances")
    p.add_argument("--bounds", default=None, help="add lower bounds and certified gaps (a registered relaxation)")
    _plugin_option(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("bench", help="time the methods on closed-loop instances of several fleet sizes",
                       epilog="example: relaxmpc bench --family extended --sizes 3,20 --out bench-ext")
    p.add_argument("--family", choices=["steady", "transient", "extended"], default="steady",
                   help="instances: closed-loop steady states, transient fleets, or the paper problem and each "
                        "extension of examples/ on both (default steady)")
    p.add_argument("--sizes", default=None, help="fleet sizes (default: steady 3,5,10,20,50; transient 3,...,200; "
                                                 "extended 3,20,50,100)")
    p.add_argument("--methods", default=None, help="extra method[:backend] entries to time (e.g. a plug-in's)")
    p.add_argument("--out", default="bench", help="the folder of bench.csv and the report (default bench)")
    _plugin_option(p)
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("sweep", help="run a Monte Carlo sweep (TOML) on a local pool or a Dask cluster",
                       epilog="example: relaxmpc sweep experiments/monte_carlo.toml --out mc --workers 2")
    p.add_argument("config", help="a sweep TOML file (grid, repetitions, seed, [scenario]); it runs no code")
    p.add_argument("--out", required=True, help="the folder of results.csv and config.json (resumed when the "
                                                "configuration is the same)")
    p.add_argument("--workers", type=_positive_int, default=None, help="local processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://host:8786 or tls://...")
    p.add_argument("--tls-ca-file", default=None, help="TLS: the cluster's CA certificate (with tls://)")
    p.add_argument("--tls-cert", default=None, help="TLS: this client's certificate")
    p.add_argument("--tls-key", default=None, help="TLS: this client's private key")
    p.add_argument("--worker-timeout", type=_positive_float, default=None,
                   help="seconds to wait for a Dask worker to join before giving up (default 60)")
    p.add_argument("--verify-fraction", type=_fraction, default=None,
                   help="share of the cluster's rows recomputed here, besides the first (default 0.05; 0: the "
                        "first only)")
    _plugin_option(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("sweep-report", help="summary tables and figures of a sweep",
                       epilog="example: relaxmpc sweep-report mc")
    p.add_argument("dir", help="a sweep's --out folder")
    p.set_defaults(func=cmd_sweep_report)

    p = sub.add_parser("reproduce", help="regenerate the paper's tables and figures",
                       epilog="example: relaxmpc reproduce --out paper_figs --workers 2")
    p.add_argument("--out", default="paper_figs", help="where the tables and figures go (default paper_figs)")
    p.add_argument("--workers", type=_positive_int, default=None, help="processes (default: all cores)")
    p.add_argument("--certify", action="store_true",
                   help="certify harder: Gurobi's stage where installed, and the five-robot loop's samples too (slow)")
    _plugin_option(p)
    p.set_defaults(func=cmd_reproduce)
    return parser


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    return f"relaxmpc: warning: {' '.join(str(message).split())[:300]}\n"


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
        import relaxmpc

        relaxmpc._command_line = True  # the environment's limits are reported here: exit 2, one line
        from .limits import apply_environment
        from .plugins import load_plugins

        apply_environment()
        load_plugins(list(args.global_plugin) + list(getattr(args, "plugin", [])))
        return int(args.func(args) or 0)
    except (UsageError, InvalidInputError, SolverNotFoundError, UnsupportedProblemError) as exc:
        if debug:
            raise
        msg = str(exc) if isinstance(exc, UsageError) else f"relaxmpc: error: {exc}"
        print(" ".join(msg.split())[:500], file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("relaxmpc: interrupted (finished work is kept; rerun to resume)", file=sys.stderr)
        return 130
    except (RelaxmpcError, Exception) as exc:  # noqa: B014 (internal failure: one-line hint)
        if debug:
            raise
        print(f"relaxmpc: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:300]} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
