"""A solved-problem corpus of SCP step QPs, saved from real SCP runs, and every QP route measured
on it against Clarabel at tight tolerance (qpsolvers' solved-problem corpus, for this project's
QP form).

:func:`record` runs SCP on a problem through a recording route (the default chain behind it), so
every step QP the method met is kept with where it came from; :func:`standard_corpus` does that
for the paper's problem and closed-loop samples, the transient family (N = 3 to 200) and every
extension of ``examples/`` (orientation term, minimum distance, user least-squares and pair
terms, bearing cone, unicycle model, drift estimate), and adds the hard cases real runs rarely
meet: degenerate (duplicated rows), tied bounds (``lo = hi``) and trust regions in which the
linearized constraints cannot be met. :func:`solve_all` solves each QP with each route and
compares it with the reference: objective, step, feasibility, the KKT residual of the route's
answer (:func:`kkt_residual`, computed from the answer alone) and the active set.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..qp import BlockMatrix, StepQP, get_solver
from ..qp.routes import ROUTES, Route

ACTIVE_TOL = 1e-7  # a constraint within this (relative) of its bound counts as active


@dataclass
class CorpusQP:
    """One step QP and where it came from."""

    qp: StepQP
    family: str
    source: str
    iteration: int


class _Recorder:
    """A route that keeps a copy of every QP it is given and solves it with the default chain."""

    def __init__(self, sink: list, family: str, source: str):
        self.sink, self.family, self.source = sink, family, source
        self.inner = None

    def solve(self, qp: StepQP):
        self.sink.append(CorpusQP(_copy(qp), self.family, self.source, len(self.sink)))
        if self.inner is None:
            from .. import qp as qpmod

            self.inner = qpmod.ROUTES["block"].factory()
        return self.inner.solve(qp)


def _copy(qp: StepQP) -> StepQP:
    H = BlockMatrix(qp.H.layout, qp.H.diag.copy(), qp.H.off.copy())
    rows = None if qp.rows is None else qp.rows.copy()
    arr = lambda a: None if a is None else np.array(a, dtype=float)  # noqa: E731
    cones = None if qp.cones is None else (sp.csr_matrix(qp.cones[0]).copy(), arr(qp.cones[1]), arr(qp.cones[2]))
    return StepQP(H, arr(qp.g), arr(qp.lo), arr(qp.hi), arr(qp.dlo), arr(qp.dhi), qp.width, rows, arr(qp.upper),
                  qp.soft, qp.penalty, cones, None if qp.origin is None else np.array(qp.origin), None,
                  None if getattr(qp, "cost_weights", None) is None else np.array(qp.cost_weights))


def record(problem, family: str, source: str, method: str = "scp-local", **options) -> list[CorpusQP]:
    """The step QPs of one SCP run on ``problem`` (the recording route takes the Python loop, so
    that every step QP passes through it)."""
    from ..solvers import solve

    sink: list[CorpusQP] = []
    name = "corpus-recorder"
    ROUTES.register(name, Route(name, lambda: _Recorder(sink, family, source), "records step QPs",
                                cones=True), replace=True)
    try:
        solve(problem, method=method, backend=name, workspace={}, **options)
    finally:
        ROUTES.unregister(name)
    return sink


# ---------------------------------------------------------------------------- the standard corpus
def _examples(problem):
    """The extensions of ``examples/`` applied to a distance problem (the same parts)."""
    import relaxmpc as rm

    N = problem.n_robots
    pairs = tuple((0, i) for i in range(1, N))

    def lengths(X):
        return np.sum(X * X, axis=2) - 1.0

    def lengths_jac(X):
        return 2.0 * X[:, :, None, :]

    def user_ls(t):
        rel = t.positions[:, 1:, :] - t.positions[:, :1, :]
        return 0.1 * rel.reshape(-1)

    def user_ls_jac(t):
        Np = t.positions.shape[0]
        rows, cols, vals = [], [], []
        row = 0
        for k in range(Np):
            for i in range(1, N):
                for d in range(2):
                    rows += [row, row]
                    cols += [(k * N + i) * 2 + d, (k * N) * 2 + d]
                    vals += [0.1, -0.1]
                    row += 1
        return rm.TermJacobian(positions=sp.csr_matrix((vals, (rows, cols)), shape=(row, Np * N * 2)))

    x1 = problem.positions[1] - problem.positions[0]
    angle = float(np.degrees(np.arctan2(x1[1], x1[0])))
    return {
        "orientation": problem.with_costs(rm.BearingTracking(edges=((0, 1),), angles_deg=(angle + 20.0,),
                                                             weight=2.0)),
        "minimum-distance": problem.with_constraints(rm.MinimumDistance(distance=1.0)),
        "pair-term": problem.with_costs(rm.PairTerm(pairs, lengths, lengths_jac, weight=0.05, name="pair")),
        "least-squares-term": problem.with_costs(rm.LeastSquaresTerm(user_ls, user_ls_jac, weight=1.0,
                                                                     name="user-ls")),
        "bearing-cone": problem.with_constraints(rm.BearingCone(edges=((0, 1),), angles_deg=(angle + 30.0,),
                                                                half_angle_deg=20.0,
                                                                steps=(problem.prediction_horizon,))),
        "drift": problem.replace(drift=np.tile([0.1, -0.05], (N, 1))),
    }


def _unicycle(seed: int):
    import relaxmpc as rm

    from ..modelling.formation import Formation

    rng = np.random.default_rng(seed)
    model = rm.Unicycle(v_max=3.0, omega_max=2.0)
    formation = Formation.isosceles()
    p = formation.positions + rng.normal(scale=0.4, size=(3, 2))
    states = np.column_stack([p[1:], rng.uniform(-1, 1, 2)])
    return rm.DistanceMPC.from_formation(formation, positions=p, previous_inputs=np.zeros((3, 2)),
                                         leader_inputs=np.tile([1.0, 0.2], (20, 1)), model=model,
                                         follower_states=states, input_limits_override=model.input_limits(0.05))


def standard_corpus(scale: str = "full") -> list[CorpusQP]:
    """The corpus of the module docstring: ``"full"`` (N up to 200, more states; 500+ QPs),
    ``"small"`` (N up to 20) or ``"tiny"`` (N up to 5, the extensions on the paper's problem:
    what the default test suite solves with every route)."""
    if scale not in ("full", "small", "tiny"):
        raise ValueError(f"unknown corpus scale {scale!r}")
    from ..paper import paper_problem
    from .transient import transient_instances

    out: list[CorpusQP] = []
    paper = paper_problem("distance")
    for method in ("scp-local", "scp"):
        out += record(paper, "paper", f"t=0 {method}", method=method)
    sizes = {"full": (3, 5, 10, 20, 50, 100, 200), "small": (3, 5, 10, 20), "tiny": (3, 5)}[scale]
    per = {"full": 4, "small": 2, "tiny": 1}[scale]
    for meta, problem in transient_instances(sizes, per_size=per):
        if problem.n_robots >= 100 and meta["sample"] >= 2:
            continue
        out += record(problem, f"transient-N{problem.n_robots}", f"{meta['scenario']} {meta['sample']}")
    extra_sizes = {"full": (5, 20, 50), "small": (5, 20), "tiny": ()}[scale]
    bases = [("paper", paper)] + [(f"transient N{p.n_robots}", p) for _, p in
                                  transient_instances(extra_sizes, per_size=1)]
    for tag, base in bases:
        for name, problem in _examples(base).items():
            out += record(problem, f"extension-{name}", tag)
    for seed in range({"full": 4, "small": 2, "tiny": 1}[scale]):
        out += record(_unicycle(seed), "extension-unicycle", f"seed {seed}")
    out += hard_cases(out)
    return out


def hard_cases(corpus: list[CorpusQP]) -> list[CorpusQP]:
    """Degenerate, tied-bound and trust-region-infeasible variants of some recorded QPs."""
    out = []
    rng = np.random.default_rng(0)
    picks = [c for c in corpus if c.qp.n <= 200]
    with_rows = [c for c in picks if c.qp.n_rows]
    for k, c in enumerate(picks[:: max(1, len(picks) // 25)]):
        qp = _copy(c.qp)
        tied = rng.choice(qp.n, size=max(1, qp.n // 8), replace=False)
        qp.lo[tied] = qp.hi[tied] = np.clip(0.0, qp.lo[tied], qp.hi[tied])  # δ fixed: lo = hi
        out.append(CorpusQP(qp, "hard-tied-bounds", f"{c.family} {c.source}", k))
    for k, c in enumerate(with_rows[:: max(1, len(with_rows) // 20)]):
        qp = _copy(c.qp)
        qp.rows = sp.vstack([qp.rows, qp.rows[:1]], format="csr")  # a duplicated row: degenerate
        qp.upper = np.concatenate([qp.upper, qp.upper[:1]])
        qp.origin = None
        out.append(CorpusQP(qp, "hard-degenerate", f"{c.family} {c.source}", k))
        infeasible = _copy(c.qp)
        # every row asks for more than the trust region allows: only slack can meet them
        reach = np.abs(infeasible.rows) @ np.maximum(np.abs(infeasible.lo), np.abs(infeasible.hi))
        infeasible.upper = -np.asarray(reach).reshape(-1) - 0.1
        infeasible.origin = None
        out.append(CorpusQP(infeasible, "hard-infeasible-region", f"{c.family} {c.source}", k))
    return out


# ---------------------------------------------------------------------------- checking answers
def _one_sided(qp: StepQP):
    """The canonical QP over x = (δ, s) as ``min ½xᵀPx + qᵀx`` s.t. ``G x >= h`` (finite rows)."""
    f = qp.sparse_form()
    n_x = f["P"].shape[0]
    I = sp.eye(n_x, format="csr")
    parts, rhs = [], []
    for M, lo, up in ((I, f["lb"], f["ub"]), (sp.csr_matrix(f["A"]), f["l"], f["u"])):
        if M.shape[0] == 0:
            continue
        fl, fu = np.isfinite(lo), np.isfinite(up)
        parts += [M[np.flatnonzero(fl)], -M[np.flatnonzero(fu)]]
        rhs += [lo[fl], -up[fu]]
    G = sp.vstack(parts, format="csr") if parts else sp.csr_matrix((0, n_x))
    return f["P"], f["q"], G, np.concatenate(rhs) if rhs else np.zeros(0)


def full_point(qp: StepQP, delta: np.ndarray) -> np.ndarray:
    """x = (δ, s) with each soft row's slack at its best value for δ."""
    if qp.soft and qp.n_rows:
        s = np.maximum(0.0, qp.rows @ delta - qp.upper)
        return np.concatenate([delta, s])
    return np.asarray(delta, dtype=float)


def kkt_residual(qp: StepQP, delta: np.ndarray) -> float:
    """The KKT residual of an answer, from the answer alone: the largest of its constraint
    violation and of the stationarity residual ``||Px + q - Gᵀλ||∞`` for the best multipliers
    ``λ >= 0`` on the constraints active at it (non-negative least squares; beyond 200 active
    constraints a sparse bounded least squares, whose λ still bounds the residual from above), relative to
    ``max(1, ||q||∞)``. Zero for the exact solution; cones (the norm set) are not covered."""
    from scipy.optimize import nnls

    P, q, G, h = _one_sided(qp)
    x = full_point(qp, delta)
    scale = max(1.0, float(np.max(np.abs(q), initial=0.0)))
    value = G @ x - h
    violation = float(np.max(-value, initial=0.0))
    active = np.flatnonzero(value <= ACTIVE_TOL * np.maximum(1.0, np.abs(h)))
    grad = P @ x + q
    if active.size and active.size <= 200:
        A = G[active].toarray().T
        lam, _ = nnls(A, grad, maxiter=50 * max(1, active.size))
        grad = grad - A @ lam
    elif active.size:  # many active rows: any λ >= 0 bounds the residual from above; a sparse solve
        from scipy.optimize import lsq_linear

        A = sp.csr_matrix(G[active].T)
        fit = lsq_linear(A, grad, bounds=(0.0, np.inf), method="trf", lsmr_tol="auto", max_iter=500)
        grad = grad - A @ fit.x
    return max(violation, float(np.max(np.abs(grad), initial=0.0))) / scale


def active_set(qp: StepQP, delta: np.ndarray) -> frozenset:
    """The constraints active at an answer (indices of the one-sided rows)."""
    _, _, G, h = _one_sided(qp)
    value = G @ full_point(qp, delta) - h
    return frozenset(np.flatnonzero(value <= ACTIVE_TOL * np.maximum(1.0, np.abs(h))).tolist())


def solve_all(corpus: list[CorpusQP], routes: list[str], reference: str = "clarabel",
              max_vars: dict | None = None, kkt_max_vars: int = 800, progress=None,
              max_rows: dict | None = None) -> list[dict]:
    """One row per QP and route: status, the route that solved it, objective and step against the
    reference, violation, KKT residual, whether the active set matches, solve time (s).
    ``max_vars`` and ``max_rows``: per route, the largest QP it is given (slow dense or reference
    routes); the KKT residual
    (a dense non-negative least squares) is computed up to ``kkt_max_vars`` variables (NaN
    beyond); ``progress(i, n)`` is called after each QP."""
    rows = []
    store: dict = {}
    for index, item in enumerate(corpus):
        if progress is not None:
            progress(index, len(corpus))
        qp = item.qp
        ref = _solve(reference, qp, store, index)
        ref_x = ref.z if ref.success else None
        ref_obj = qp.objective(ref_x) if ref_x is not None else math.nan
        ref_active = active_set(qp, ref_x) if ref_x is not None else None
        for route in routes:
            if max_vars and qp.n > max_vars.get(route, math.inf):
                continue
            if max_rows and qp.n_rows > max_rows.get(route, math.inf):
                continue
            entry = ROUTES[route]
            refused = entry.unsupported(qp.cones is not None, qp.n, qp.n_rows > 0)
            row = dict(qp=index, family=item.family, n=qp.n, rows=qp.n_rows, route=route)
            if refused:
                rows.append({**row, "status": "refused", "solved_by": "", "objective_gap": math.nan,
                             "step_error": math.nan, "violation": math.nan, "kkt": math.nan,
                             "same_active_set": math.nan, "time_s": 0.0})
                continue
            started = time.perf_counter()
            out = _solve(route, qp, store, index)
            elapsed = time.perf_counter() - started
            if out.success:
                x = np.asarray(out.z[: qp.n])
                obj = qp.objective(x)
                rows.append({**row, "status": out.status, "solved_by": out.route,
                             "objective_gap": (obj - ref_obj) / max(1.0, abs(ref_obj)),
                             "step_error": float(np.max(np.abs(x - ref_x))) if ref_x is not None else math.nan,
                             "violation": qp.violation(x),
                             "kkt": kkt_residual(qp, x) if qp.cones is None and qp.n <= kkt_max_vars else math.nan,
                             "same_active_set": float(active_set(qp, x) == ref_active) if ref_active is not None
                             else math.nan, "time_s": elapsed})
            else:
                rows.append({**row, "status": out.status, "solved_by": out.route, "objective_gap": math.nan,
                             "step_error": math.nan, "violation": math.nan, "kkt": math.nan,
                             "same_active_set": math.nan, "time_s": elapsed})
    return rows


def _solve(route: str, qp: StepQP, store: dict, index: int):
    solver = get_solver(route, ("corpus", index), store)
    out = solver.solve(replace(qp, origin=None, factor=None))
    store.pop(("qp-route", route, ("corpus", index)), None)
    return out
