"""The extended-problem benchmark (``relaxmpc bench --family extended``): the paper's problem and
each extension of ``examples/`` on the steady and transient families, the single-start and the
default SCP against the raw CasADi call of IPOPT on the NLP built from the same terms, in one
process, from the same start; J compared too.

Extensions, applied through the public API to each distance problem of a family:

* ``orientation``: a bearing term on the edges from the leader (the formation's own bearings);
* ``minimum-distance``: every pair at least 0.6 times the shortest desired distance apart;
* ``user-least-squares``: the same bearing residuals as a user :class:`~relaxmpc.LeastSquaresTerm`
  written in NumPy (sparse Jacobian), assembled from its Jacobian;
* ``user-pair-term``: the same again as a :class:`~relaxmpc.PairTerm` (the documented protocol
  for terms on pairs of robots);
* ``bearing-cone``: the leader edges within 30 degrees of their bearings at the last step;
* ``unicycle``: the followers as unicycles (headings along their previous velocity);
* ``drift``: a constant drift estimate (0.2, -0.1) m/s on every robot.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.sparse as sp

EXTENSIONS = ("orientation", "minimum-distance", "user-least-squares", "user-pair-term", "bearing-cone",
              "unicycle", "drift")
BUILTIN = ("orientation", "minimum-distance", "bearing-cone", "unicycle", "drift")
USER = ("user-least-squares", "user-pair-term")
SIZES = (3, 20, 50, 100)
NO_WORSE = 1e-6
EXTENDED_COLUMNS = ["family", "n_robots", "extension", "instances", "scp_local_ms", "scp_ms", "ipopt_raw_ms",
                    "local_vs_paper", "default_vs_paper", "local_speedup_vs_ipopt", "default_speedup_vs_ipopt",
                    "local_no_worse", "default_no_worse", "median_local_gap", "median_iterations"]


def _leader_edges(problem) -> tuple:
    edges = tuple(e for e in problem.edges if 0 in e)
    return edges if edges else (problem.edges[0],)


def _bearings(problem, edges) -> np.ndarray:
    P = problem.formation_positions
    return np.array([P[b] - P[a] for a, b in edges])


def _bearing_residuals(bearings):
    """The bearing term's residuals written on pair vectors: ``x - |x| b`` (and their derivative)."""
    def residuals(X):
        length = np.linalg.norm(X, axis=2, keepdims=True)
        return X - length * bearings[None]

    def jacobian(X):
        length = np.maximum(np.linalg.norm(X, axis=2, keepdims=True), 1e-12)
        unit = X / length
        return np.eye(2)[None, None] - bearings[None, :, :, None] * unit[:, :, None, :]

    return residuals, jacobian


def _casadi_bearing(edges, bearings):
    def expression(sym):
        import casadi as ca

        out = []
        N = sym.n_robots
        for k in range(sym.prediction_horizon):
            for (a, b), beta in zip(edges, bearings):
                head, tail = (k * N + b) * 2, (k * N + a) * 2
                x = sym.positions[head:head + 2] - sym.positions[tail:tail + 2]
                length = ca.sqrt(x[0] ** 2 + x[1] ** 2 + 1e-24)
                out += [x[0] - length * beta[0], x[1] - length * beta[1]]
        return ca.vertcat(*out)

    return expression


def _user_least_squares(problem):
    """The bearing residuals as a user least-squares term: NumPy residuals, a sparse Jacobian in
    the positions (what an outside researcher writes)."""
    import relaxmpc as rm

    edges = _leader_edges(problem)
    beta = _bearings(problem, edges)
    beta = beta / np.linalg.norm(beta, axis=1, keepdims=True)
    res, jac = _bearing_residuals(beta)
    a = np.array([e[0] for e in edges])
    b = np.array([e[1] for e in edges])
    N, Np = problem.n_robots, problem.prediction_horizon
    m = len(edges)
    k = np.arange(Np)[:, None, None, None]
    e_ = np.arange(m)[None, :, None, None]
    r_ = np.arange(2)[None, None, :, None]
    d_ = np.arange(2)[None, None, None, :]
    rows = np.broadcast_to(((k * m + e_) * 2 + r_), (Np, m, 2, 2)).ravel()
    head = np.broadcast_to(((k * N + b[None, :, None, None]) * 2 + d_), (Np, m, 2, 2)).ravel()
    tail = np.broadcast_to(((k * N + a[None, :, None, None]) * 2 + d_), (Np, m, 2, 2)).ravel()

    def residuals(t):
        X = t.positions[:, b, :] - t.positions[:, a, :]
        return res(X).reshape(-1)

    def jacobian(t):
        X = t.positions[:, b, :] - t.positions[:, a, :]
        J = jac(X).ravel()
        return rm.TermJacobian(positions=sp.csr_matrix((np.concatenate([J, -J]), (np.concatenate([rows, rows]),
                                                        np.concatenate([head, tail]))), shape=(Np * m * 2, Np * N * 2)))

    return rm.LeastSquaresTerm(residuals, jacobian, weight=2.0, name="user-bearing",
                               casadi_function=_casadi_bearing(edges, beta))


def _user_pair_term(problem):
    import relaxmpc as rm

    edges = _leader_edges(problem)
    beta = _bearings(problem, edges)
    beta = beta / np.linalg.norm(beta, axis=1, keepdims=True)
    res, jac = _bearing_residuals(beta)
    return rm.PairTerm(edges, res, jac, weight=2.0, name="user-pair-bearing",
                       casadi_function=_casadi_bearing(edges, beta))


def _unicycle(problem):
    import relaxmpc as rm

    model = rm.Unicycle(v_max=5.0, omega_max=3.0)
    prev = problem.previous_inputs
    headings = np.arctan2(prev[1:, 1], prev[1:, 0])
    states = np.column_stack([problem.positions[1:], headings])
    speed = np.linalg.norm(prev, axis=1)
    previous = np.column_stack([speed, np.zeros(len(speed))])
    previous[1:, 0] = np.minimum(previous[1:, 0], model.v_max)
    return problem.replace(model=model, follower_states=states, previous_inputs=previous,
                           input_limits_override=model.input_limits(problem.sample_time), initial_guess=None)


def extend(problem, name: str):
    """A distance problem with one extension of the module docstring."""
    import relaxmpc as rm

    if name == "paper":
        return problem
    if name == "orientation":
        edges = _leader_edges(problem)
        return problem.with_costs(rm.BearingTracking(edges=edges, bearings=_bearings(problem, edges), weight=2.0))
    if name == "minimum-distance":
        return problem.with_constraints(rm.MinimumDistance(distance=0.6 * float(np.min(problem.desired_distances))))
    if name == "user-least-squares":
        return problem.with_costs(_user_least_squares(problem))
    if name == "user-pair-term":
        return problem.with_costs(_user_pair_term(problem))
    if name == "bearing-cone":
        edges = _leader_edges(problem)
        return problem.with_constraints(rm.BearingCone(edges=edges, bearings=_bearings(problem, edges),
                                                       half_angle_deg=30.0, steps=(problem.prediction_horizon,)))
    if name == "unicycle":
        return _unicycle(problem)
    if name == "drift":
        return problem.replace(drift=np.tile([0.2, -0.1], (problem.n_robots, 1)))
    raise ValueError(f"unknown extension {name!r}")


def family_instances(family: str, n_robots: int, count: int) -> list:
    """Distance problems of the steady (closed-loop states with their warm starts) or transient
    family at one size."""
    if family == "steady":
        from .bench import bench_instances

        return bench_instances(n_robots, "complete" if n_robots == 3 else "minimally-rigid", count)
    from .transient import transient_instances

    return [p for _, p in transient_instances((n_robots,), per_size=count)]


def _best(call, repeats: int):
    out = call()
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        out = call()
        best = min(best, time.perf_counter() - started)
    return best, out


def _count(n: int) -> int:
    return 6 if n <= 3 else (4 if n <= 20 else (3 if n <= 50 else 2))


def _repeats(n: int) -> int:
    return 15 if n <= 3 else (5 if n <= 20 else 3)


def measure(problem, repeats: int, have_casadi: bool) -> dict:
    """Times (s) and objectives of scp-local, scp and the raw IPOPT call on one problem."""
    from ..solvers import solve

    z0 = problem.default_guess()
    t_local, r_local = _best(lambda: solve(problem, method="scp-local", initial_guess=z0), repeats)
    t_default, r_default = _best(lambda: solve(problem, method="scp", initial_guess=z0), max(1, repeats // 2))
    out = dict(local_s=t_local, default_s=t_default, local_J=r_local.objective, default_J=r_default.objective,
               local_status=r_local.status, default_status=r_default.status, iterations=r_local.iterations,
               ipopt_s=math.nan, ipopt_J=math.nan)
    if have_casadi:
        from ..solvers import ipopt

        call = ipopt.raw_call(problem, z0.reshape(-1), tol=1e-8)
        t_ipopt, res = _best(call, max(1, repeats // 3))
        z = np.array(res["x"]).reshape(-1)[: problem.n_vars]
        out.update(ipopt_s=t_ipopt, ipopt_J=problem.objective(z) if problem.constraint_violation(z) <= 1e-6
                   else math.nan)
    return out


def run_extended_bench(sizes=None, families=("steady", "transient"), progress: bool = True) -> list[dict]:
    """Rows of :data:`EXTENDED_COLUMNS`, one per family, size and extension (``paper`` first)."""
    try:
        import casadi  # noqa: F401

        have_casadi = True
    except ImportError:  # pragma: no cover
        have_casadi = False
    sizes = sizes or SIZES
    rows = []
    for family in families:
        for n in sizes:
            problems = family_instances(family, n, _count(n))
            per = {}
            for name in ("paper",) + EXTENSIONS:
                measured = []
                for problem in problems:
                    measured.append(measure(extend(problem, name), _repeats(n), have_casadi))
                per[name] = measured
                if progress:
                    import sys

                    print(f"bench extended: {family} N = {n} {name}", file=sys.stderr, flush=True)
            base = per["paper"]
            for name, measured in per.items():
                local = float(np.median([m["local_s"] for m in measured]))
                default = float(np.median([m["default_s"] for m in measured]))
                ipopt_ = float(np.median([m["ipopt_s"] for m in measured]))
                ratio_l = float(np.median([m["local_s"] / b["local_s"] for m, b in zip(measured, base)]))
                ratio_d = float(np.median([m["default_s"] / b["default_s"] for m, b in zip(measured, base)]))
                finite = [m for m in measured if math.isfinite(m["ipopt_J"])]
                no_worse_l = sum(m["local_J"] <= m["ipopt_J"] * (1 + NO_WORSE) + 1e-12 for m in finite)
                no_worse_d = sum(m["default_J"] <= m["ipopt_J"] * (1 + NO_WORSE) + 1e-12 for m in finite)
                gaps = [(m["local_J"] - m["ipopt_J"]) / max(1.0, abs(m["ipopt_J"])) for m in finite]
                rows.append(dict(
                    family=family, n_robots=n, extension=name, instances=len(measured), scp_local_ms=1e3 * local,
                    scp_ms=1e3 * default, ipopt_raw_ms=1e3 * ipopt_, local_vs_paper=ratio_l, default_vs_paper=ratio_d,
                    local_speedup_vs_ipopt=float(np.median([m["ipopt_s"] / m["local_s"] for m in measured])),
                    default_speedup_vs_ipopt=float(np.median([m["ipopt_s"] / m["default_s"] for m in measured])),
                    local_no_worse=f"{no_worse_l}/{len(finite)}", default_no_worse=f"{no_worse_d}/{len(finite)}",
                    median_local_gap=float(np.median(gaps)) if gaps else math.nan,
                    median_iterations=float(np.median([m["iterations"] for m in measured]))))
    return rows


def write_extended_bench(rows: list[dict], out) -> str:
    """``bench.csv`` and ``bench.md`` (a table per family and the targets) into ``out``."""
    from pathlib import Path

    from ..io import atomic_write_text
    from ..results import write_table
    from .transient import machine

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_table(out / "bench.csv", rows, EXTENDED_COLUMNS, digits=4)
    lines = [f"extended problems, {machine()}", "",
             "Times are the best of repeated whole `relaxmpc.solve` calls per instance, medians over the "
             "instances; ratios per instance against the plain paper problem of the same instance; IPOPT is the "
             "raw CasADi call on the NLP built from the same terms (exact Hessian), from the same start. Kernels "
             "were compiled before timing.", ""]
    for family in dict.fromkeys(r["family"] for r in rows):
        lines += [f"## {family}", "", "| N | extension | scp-local ms | x paper | scp ms | x paper | raw IPOPT ms | "
                  "local speed-up | J no worse (local / default) |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if r["family"] != family:
                continue
            lines.append(f"| {r['n_robots']} | {r['extension']} | {r['scp_local_ms']:.3g} | "
                         f"{r['local_vs_paper']:.2f} | {r['scp_ms']:.3g} | {r['default_vs_paper']:.2f} | "
                         f"{r['ipopt_raw_ms']:.3g} | "
                         f"{r['local_speedup_vs_ipopt']:.1f}x | {r['local_no_worse']} / {r['default_no_worse']} |")
        lines.append("")
    text = "\n".join(lines) + "\n"
    atomic_write_text(out / "bench.md", text)
    return text
