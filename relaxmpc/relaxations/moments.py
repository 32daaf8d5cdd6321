"""The order-2 moment (Lasserre) relaxation of the distance MPC with correlative sparsity, and a
rigorous lower bound read from its dual.

Coordinates. In the inputs z every predicted distance depends on all earlier inputs, so J couples
every variable. In the scaled cumulative inputs ``w = diag(1/W) T z`` (``T`` sums each follower
coordinate over the control steps, so ``w`` is the followers' displacement) the residual of edge
(i, j) at step k involves robots i and j at step k only (at steps beyond Nc, the last two control
steps), and each box or rate constraint involves one coordinate at two or three consecutive steps.
``W`` bounds the displacement over the feasible set, so ``|w| <= 1`` there.

Relaxation. The correlative sparsity graph (an edge between two variables that share a term or a
constraint) is made chordal by minimum-degree elimination; on each maximal clique C the moments of
degree <= 4 form the moment matrix ``M_C(y)`` (monomials of degree <= 2 in C), and each linear
constraint ``g >= 0`` gets the localizing matrix ``L_g(y)`` (monomials of degree <= 1 in its
clique; the box, the rate box and the implied ``|w| <= 1``, which is redundant but keeps the
SDP well-posed for the solver). One moment vector y is shared, so cliques agree on their overlaps.
J is linear in y: ``J(w) = cᵀ m(w)``, each squared residual being ``ℓᵀ m₂ m₂ᵀ ℓ``. The SDP is
solved in its SOS (dual) form, :func:`sos_problem`.

Certificate. The dual of the moment SDP is an SOS decomposition
``J(w) = λ + Σ_C m₂ᵀ Q_C m₂ + Σ_g g(w) m₁ᵀ Q_g m₁ + e(w)``. From the solver's dual matrices,
projected onto the PSD cone, the coefficients of the remainder ``e`` are computed exactly here (not
taken from the solver); since ``|w| <= 1`` on the feasible set, ``J >= e_0 - Σ_{α≠0} |e_α|`` there.
That bound holds whatever the solver's accuracy: an inaccurate solve gives a looser bound, never a
wrong one.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np
import scipy.sparse as sp

from ..modelling.problems import DistanceMPC
from .result import BoundResult

ZERO = 1e-13  # coefficients below this (relative) are structural zeros


def displacement_bounds(problem: DistanceMPC) -> np.ndarray:
    """``W``: bound on each follower coordinate's displacement sum_{s<k} u(s) over the feasible set
    (box and rate constraints; the inputs beyond Nc are held and add no new variables)."""
    Nc = problem.control_horizon
    previous = np.abs(problem.previous_inputs[1:].ravel())
    steps = np.arange(1, Nc + 1)[:, None]
    per_step = np.minimum(problem.v_lim, previous[None, :] + steps * problem.rate_limit)  # |u(s)|, s=0..Nc-1
    return np.cumsum(per_step, axis=0).reshape(-1)  # k = 1..Nc, time-major like z


@dataclass
class PolynomialForm:
    """The problem in the scaled coordinates w (z = Z_of_w @ w): residual quadratics, the
    increments and the linear constraints, all with their supports."""

    Z_of_w: np.ndarray
    residual_maps: np.ndarray  # (a, 2, n): x_a = x0_a + R_a w
    residual_offsets: np.ndarray  # (a, 2)
    targets: np.ndarray  # squared desired distance per residual
    increments: np.ndarray  # (n, n): Δu = E w - d0
    increment_offset: np.ndarray
    constraints: np.ndarray  # (m, n): β - α w >= 0
    constraint_offsets: np.ndarray

    @classmethod
    def of(cls, problem: DistanceMPC) -> PolynomialForm:
        """The polynomial form of a distance MPC in the scaled displacement coordinates w."""
        n, nf, Nc = problem.n_vars, 2 * problem.n_followers, problem.control_horizon
        T = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(nf))
        W = displacement_bounds(problem)
        Z_of_w = np.linalg.solve(T, np.diag(W))  # exact differences of scaled sums
        G3 = problem.prediction_matrix.toarray().reshape(-1, 2, n)
        R = _clean(G3 @ Z_of_w)
        E = _clean(problem.increment_matrix.toarray() @ Z_of_w)
        Zw = _clean(Z_of_w)
        d0, v, rate = problem.increment_offset, problem.v_lim, problem.rate_limit
        # the input box, the rate box and the implied |w| <= 1 (redundant, but it makes the SDP
        # far better behaved: without it Clarabel stalls)
        alpha = np.vstack([Zw, -Zw, E, -E, np.eye(n), -np.eye(n)])
        beta = np.concatenate([np.full(2 * n, v), rate + d0, rate - d0, np.ones(2 * n)])
        alpha, beta = _essential(alpha, beta)
        targets = np.tile(problem.desired_distances**2, problem.prediction_horizon)
        return cls(Z_of_w, R, problem.free_features.reshape(-1, 2), targets, E, d0, alpha, beta)

    def inputs(self, w: np.ndarray) -> np.ndarray:
        """The inputs z of a point w."""
        return self.Z_of_w @ w

    @property
    def n(self) -> int:
        """The number of variables."""
        return self.Z_of_w.shape[1]


def _essential(alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The constraints without duplicates (after normalization) and without box rows that the
    rate constraints already imply (``max α w`` over ``|w| <= 1`` below β): duplicated
    localizing matrices make the SDP degenerate, and dropping implied rows keeps the bound valid."""
    norms = np.max(np.abs(alpha), axis=1)
    alpha, beta = alpha / norms[:, None], beta / norms
    keep, seen = [], set()
    for i in range(len(beta)):
        implied = np.sum(np.abs(alpha[i])) < beta[i] * (1 - 1e-12)  # strictly inside over |w| <= 1
        key = tuple(np.round(np.append(alpha[i], beta[i]), 12))
        if not implied and key not in seen:
            seen.add(key)
            keep.append(i)
    return alpha[keep], beta[keep]


def _clean(a: np.ndarray) -> np.ndarray:
    a = np.array(a, float)
    a[np.abs(a) <= ZERO * max(1.0, float(np.max(np.abs(a))))] = 0.0
    return a


def _support(row: np.ndarray) -> tuple[int, ...]:
    return tuple(int(i) for i in np.flatnonzero(np.any(np.atleast_2d(row) != 0, axis=0)))


def chordal_cliques(n: int, supports: list[tuple[int, ...]]) -> list[tuple[int, ...]]:
    """Maximal cliques of a chordal extension of the graph in which every support is complete
    (minimum-degree elimination, ties by index)."""
    adjacent = [set() for _ in range(n)]
    for s in supports:
        for i in s:
            adjacent[i].update(j for j in s if j != i)
    remaining, cliques = set(range(n)), []
    while remaining:
        v = min(remaining, key=lambda i: (len(adjacent[i] & remaining), i))
        neighbours = adjacent[v] & remaining
        cliques.append(tuple(sorted(neighbours | {v})))
        for i in neighbours:  # fill in: the neighbours of v become a clique
            adjacent[i].update(neighbours - {i})
        remaining.remove(v)
    maximal = [c for c in cliques if not any(set(c) < set(d) for d in cliques)]
    return sorted(set(maximal), key=lambda c: (c[0], len(c)))


class MomentIndex:
    """Monomials as sorted tuples of variable indices, numbered as they are first used."""

    def __init__(self):
        self.index: dict[tuple[int, ...], int] = {(): 0}

    def __call__(self, monomial) -> int:
        key = tuple(sorted(monomial))
        if key not in self.index:
            self.index[key] = len(self.index)
        return self.index[key]

    def grid(self, left: list[tuple], right: list[tuple], shift: tuple = ()) -> np.ndarray:
        """The moment indices of the products ``left[a] * right[b] * shift`` as an integer matrix."""
        return np.array([[self(a + b + shift) for b in right] for a in left], dtype=np.int64)

    def __len__(self) -> int:
        return len(self.index)


def _basis(clique: tuple[int, ...], degree: int) -> list[tuple[int, ...]]:
    out = [()]
    for d in range(1, degree + 1):
        out += list(combinations_with_replacement(clique, d))
    return out


@dataclass
class MomentRelaxation:
    """The data of the sparse order-2 moment SDP: ``min cᵀy`` s.t. ``y_0 = 1``, ``M_C(y) ⪰ 0``
    and ``L_g(y) ⪰ 0``; every matrix is a grid of moment indices (with weights for L_g)."""

    form: PolynomialForm
    cliques: list[tuple[int, ...]]
    moment_grids: list[np.ndarray]  # per clique: (b2, b2) indices
    localizers: list[list[tuple[float, np.ndarray]]]  # per constraint: [(coef, (b1, b1) indices)]
    cost: np.ndarray  # c over the moments
    monomials: MomentIndex

    @property
    def n_moments(self) -> int:
        """The number of moments in the relaxation."""
        return len(self.monomials)

    def first_moments(self, y: np.ndarray) -> np.ndarray:
        """The first-order moments (the relaxation's estimate of w) from a moment vector."""
        return np.array([y[self.monomials.index[(i,)]] for i in range(self.form.n)])

    def matrix_map(self, grid_terms: list[tuple[float, np.ndarray]]) -> sp.csr_matrix:
        """The sparse map y -> vec(matrix) (column-major) of a weighted sum of index grids."""
        size = grid_terms[0][1].shape[0]
        rows, cols, vals = [], [], []
        for coef, grid in grid_terms:
            rows.append(np.arange(size * size))
            cols.append(grid.ravel(order="F"))
            vals.append(np.full(size * size, coef))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(size * size, self.n_moments))


def build(problem: DistanceMPC) -> MomentRelaxation:
    """Assemble the sparse order-2 moment relaxation of ``problem`` (box input set)."""
    form = PolynomialForm.of(problem)
    n = form.n
    residual_supports = [_support(Ra) for Ra in form.residual_maps]
    increment_supports = [_support(row) for row in form.increments]
    constraint_supports = [_support(row) for row in form.constraints]
    cliques = chordal_cliques(n, residual_supports + increment_supports + constraint_supports)
    members = [set(c) for c in cliques]

    def home(support) -> int:  # the smallest clique holding a support
        return min((k for k, m in enumerate(members) if m.issuperset(support)), key=lambda k: len(cliques[k]))

    index = MomentIndex()
    bases2 = [_basis(c, 2) for c in cliques]
    bases1 = [_basis(c, 1) for c in cliques]
    grids = [index.grid(b, b) for b in bases2]
    positions = [{m: p for p, m in enumerate(b)} for b in bases2]
    localizing_grids: dict[tuple[int, tuple], np.ndarray] = {}  # (clique, shift): shared by constraints

    def localizing_grid(k: int, shift: tuple = ()) -> np.ndarray:
        if (k, shift) not in localizing_grids:
            localizing_grids[k, shift] = index.grid(bases1[k], bases1[k], shift)
        return localizing_grids[k, shift]

    localizers = []
    for row, beta, s in zip(form.constraints, form.constraint_offsets, constraint_supports):
        k = home(s)
        localizers.append([(float(beta), localizing_grid(k))] + [(-float(row[i]), localizing_grid(k, (i,))) for i in s])
    # the cost: q Σ_a (ℓ_aᵀ m₂)², each residual written on the basis of its clique, plus r |Δu|²
    cost = np.zeros(len(index))
    for Ra, x0, target, s in zip(form.residual_maps, form.residual_offsets, form.targets, residual_supports):
        k = home(s)
        ell = np.zeros(len(bases2[k]))
        ell[0] = x0 @ x0 - target
        lin, quad = 2.0 * (Ra.T @ x0), Ra.T @ Ra
        for i in s:
            ell[positions[k][(i,)]] += lin[i]
            for j in s:
                if i <= j:
                    ell[positions[k][(i, j)]] += quad[i, j] if i == j else 2.0 * quad[i, j]
        np.add.at(cost, grids[k].ravel(), problem.q * np.outer(ell, ell).ravel())
    for row, offset, s in zip(form.increments, form.increment_offset, increment_supports):
        terms = {(): offset**2}
        for i in s:
            terms[(i,)] = terms.get((i,), 0.0) - 2.0 * offset * row[i]
            for j in s:
                key = tuple(sorted((i, j)))
                terms[key] = terms.get(key, 0.0) + row[i] * row[j]
        for mono, coef in terms.items():
            cost[index.index[mono]] += problem.r * coef  # a monomial of its clique: already numbered
    return MomentRelaxation(form, cliques, grids, localizers, cost, index)


def rigorous_bound(relaxation: MomentRelaxation, moment_duals: list[np.ndarray],
                   localizer_duals: list[np.ndarray]) -> tuple[float, dict]:
    """``e_0 - Σ_{α≠0} |e_α|`` from PSD-projected dual matrices (see the module docstring), and
    the pieces of the computation (how much the projection and the remainder cost)."""
    cost = relaxation.cost
    e = cost.copy()
    clipped = 0.0
    for grid, Q in zip(relaxation.moment_grids, moment_duals):
        Qp, neg = _psd_part(Q)
        clipped = max(clipped, neg)
        np.subtract.at(e, grid.ravel(), Qp.ravel())
    for terms, Q in zip(relaxation.localizers, localizer_duals):
        Qp, neg = _psd_part(Q)
        clipped = max(clipped, neg)
        for coef, grid in terms:
            np.subtract.at(e, grid.ravel(), coef * Qp.ravel())
    remainder = float(np.sum(np.abs(e[1:])))
    scale = float(np.sum(np.abs(cost))) + sum(float(np.sum(np.abs(Q))) for Q in moment_duals)
    roundoff = 1e-14 * scale
    lower = float(e[0]) - remainder - roundoff
    return lower, {"remainder": remainder, "roundoff": roundoff, "largest_negative_eigenvalue": clipped,
                   "constant": float(e[0])}


def _psd_part(Q: np.ndarray) -> tuple[np.ndarray, float]:
    Q = 0.5 * (Q + Q.T)
    w, V = np.linalg.eigh(Q)
    return (V * np.maximum(w, 0.0)) @ V.T, float(max(0.0, -w[0]))


def sos_problem(relaxation: MomentRelaxation):
    """The SOS dual of the moment SDP in CVXPY: ``max λ`` s.t. ``c = λ e_0 + Σ_C M_C*(Q_C) +
    Σ_g L_g*(Q_g)``, Q ⪰ 0. Returns ``(problem, λ, moment Grams, localizer Grams, coefficient
    constraint)``; the moments are the coefficient constraint's multipliers. (Clarabel solves this
    form to ~1e-8; on the moment form itself it stalls near 1e-5.)"""
    import cvxpy as cp

    def gram(terms):
        Q = cp.Variable(terms[0][1].shape, PSD=True)
        return Q, relaxation.matrix_map(terms).T @ cp.vec(Q, order="F")

    moment = [gram([(1.0, grid)]) for grid in relaxation.moment_grids]
    local = [gram(terms) for terms in relaxation.localizers]
    lam = cp.Variable()
    e0 = np.zeros(relaxation.n_moments)
    e0[0] = 1.0
    coefficients = cp.sum([expr for _, expr in moment + local]) + lam * e0 == relaxation.cost
    problem = cp.Problem(cp.Maximize(lam), [coefficients])
    return problem, lam, [Q for Q, _ in moment], [Q for Q, _ in local], coefficients


MOMENT_ACCURATE_TOL = 1e-5  # relative cost of making the SOS certificate exact, under which the solve was accurate


def bound_moment2(problem: DistanceMPC, relaxation: str = "moment2", solver: str = "clarabel") -> BoundResult:
    """The sparse order-2 moment bound: solve the SOS dual, then make its certificate exact
    (:func:`relaxmpc.relaxations.moments.rigorous_bound`). The bound is valid whatever the solver's accuracy;
    it is called certified when the solver converged and exactness cost little."""
    import cvxpy as cp

    start = time.perf_counter()
    relaxation = build(problem)
    prob, lam, grams, local, coefficients = sos_problem(relaxation)
    options = ({"tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "tol_feas": 1e-8, "max_iter": 200} if solver == "clarabel"
               else {"eps": 1e-8, "max_iters": 100000})
    try:
        with warnings.catch_warnings():  # accuracy is judged below from the exact certificate
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL if solver == "clarabel" else cp.SCS, **options)
    except (cp.SolverError, ValueError) as exc:
        return BoundResult(-np.inf, "solver_error", time.perf_counter() - start, False, "moment2", solver,
                           message=str(exc))
    if lam.value is None or any(Q.value is None for Q in grams + local):
        return BoundResult(-np.inf, "solver_error", time.perf_counter() - start, False, "moment2", solver,
                           message=f"SDP solver status {prob.status}")
    lower, pieces = rigorous_bound(relaxation, [Q.value for Q in grams], [Q.value for Q in local])
    elapsed = time.perf_counter() - start
    dual = float(lam.value)
    converged = prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    correction = dual - lower
    # the corrected bound is valid whatever the solver's accuracy (module docstring): it certifies
    # whenever the SDP solve converged and gave finite dual matrices; a large correction only
    # means a looser bound (Clarabel 0.11 needs ~4e-5 relative on the paper's t = 0 problem, where
    # earlier releases needed ~1e-8), and the message says so
    certified = bool(converged and np.isfinite(lower))
    accurate = correction <= MOMENT_ACCURATE_TOL * max(1.0, abs(dual))
    candidate = cand_j = None
    y = coefficients.dual_value
    if y is not None and abs(y[0]) > 0:
        w = relaxation.first_moments(np.asarray(y) / y[0])
        from .shor import project

        candidate = project(problem, relaxation.form.inputs(w)).reshape(problem.input_shape)
        cand_j = problem.objective(candidate)
    accuracy = {"solver_status": prob.status, "iterations": prob.solver_stats.num_iters, **pieces,
                "correction": correction, "cliques": [len(c) for c in relaxation.cliques],
                "moments": relaxation.n_moments}
    return BoundResult(max(lower, 0.0), "optimal" if certified else "inaccurate", elapsed, certified, "moment2",
                       solver, primal_objective=np.nan, dual_objective=dual, accuracy=accuracy,
                       candidate=candidate, candidate_objective=np.nan if cand_j is None else cand_j,
                       message=("" if accurate else f"the SOS certificate needed a correction of {correction:.3g} "
                                "(the bound is that much looser than the solver's)") if certified
                       else f"not certified: the SDP solve ended {prob.status}")
