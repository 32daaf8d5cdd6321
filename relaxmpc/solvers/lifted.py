"""The branch and bound's node relaxation in the space of the inputs' products: a convex QP whose
weak-duality bound, from any multipliers, is at or below J on the node's box.

With the quartic of :mod:`relaxmpc.solvers.branch_bound` (inputs z, residuals
``s_t = ||c_t + M_t z||² - d_t²``), the variables are ``v = (z, X, s)``: the inputs, one product
``X_ij`` (standing for ``z_i z_j``) for every pair of inputs that meet in an edge vector (x inputs with
x inputs, y with y) and the residuals. The relaxation is::

    min  ρ ||D z - d0||² + μ ||z||² + Σ_t w s_t²     (J, with the residuals as variables)
    s.t. s_t = ||c_t||² - d_t² + 2 c_tᵀ M_t z + <M_tᵀ M_t, X>          (exact in the lifted space)
         McCormick's four inequalities on the product of every pair of *forms* of one block,
           the forms being the inputs z_i and the increments (D z - d0)_i, each within its interval
           over the box (the increments also within ±rate): products of the bounds and of the rate
           rows (RLT), which the residuals share through X,
         a square's convex side, f² <= P_ff, as a second-order cone,
         the rate rows |D z - d0| <= rate and the box.

Every feasible z of the box lifts to a feasible point ``(z, z zᵀ, s(z))`` of equal objective. Its
bound is Lagrangian weak duality: for multipliers y in the dual cone (Clarabel's, projected into it;
the box's own multipliers dropped),

    LB = min over B of  f(v) + yᵀ (A v - b),

with B the box of the lifted points (z in the box, each product and residual in its interval): the
products' part is linear and the residuals' part separable (closed forms), and the inputs' convex
quadratic is bounded by its tangent at the solver's point (:func:`relaxed_bound`). The bound is valid
however well the solver solved; with the data, the box and y as rationals the same formulas give it
exactly (:meth:`~relaxmpc.solvers.lifted.LiftedRelaxation.exact_bound`: object arrays of GMP rationals,
``gmpy2.mpq``).

The same relaxation tightens boxes against the incumbent: by the bound's reduced costs
(:func:`reduced_cost_box`, free), and by optimization-based bound tightening
(:meth:`~relaxmpc.solvers.lifted.LiftedRelaxation.tighten`: each input's range over the relaxation
with ``J <= cutoff``, each end again a weak-duality bound).

Costs, as measured: the residual rows are kept on their structural nonzeros (a dense row per
residual was three times as many entries at N = 5, and Clarabel's factorization paid for every
one), one Clarabel solver per relaxation is updated in place from box to box (the pattern never
changes), its KKT solves are not refined iteratively (40 % of an iteration; every bound is one of
weak duality, valid from any multipliers), the tightening's solves stop at a looser tolerance
(:data:`OBBT_TOL`) and skip an end that an earlier solve's relaxed point already reaches
(:data:`OBBT_REACHED`), and the exact arithmetic is GMP's (3-4 times as fast as
:class:`fractions.Fraction` here).

Measured (``benchmarks/certify/``): at the root of the paper's t = 0 problem the bound is 47.98 against
J = 49.0153, where the per-residual underestimators give 0 (and 46.7 after 12 000 nodes); on a steady
closed-loop sample each tightening round halves the box around the optimum, and 4-7 rounds certify
the root.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from gmpy2 import mpq as Rational  # GMP rationals: the exact bounds' arithmetic (3-4x faster than fractions.Fraction)

# an input's end within this fraction of its width from a relaxed point is reached (its solve could move it
# by no more); at 1e-6 the unrefined solves' points rarely count (paper t = 0: 96 solves, 73 at 1e-3)
OBBT_REACHED = 1e-3
OBBT_TOL = 1e-6  # Clarabel's gap and feasibility tolerances in the tightening's solves


@dataclass
class LiftedNode:
    """The relaxation's answer on one box: its bound, the solver's input point (clipped into the
    box), the inputs' reduced costs, and what :func:`relaxed_bound` needs to recompute the bound."""

    bound: float
    point: np.ndarray
    reduced: np.ndarray  # the inputs' reduced costs: the bound's slope along each input
    y: np.ndarray  # the multipliers in the dual cone (box rows zeroed)
    lower: np.ndarray  # the box the bound holds on
    upper: np.ndarray
    status: str
    scale: float  # sum of the bound's parts' magnitudes (its rounding is far below 1e-12 of it)


class LiftedRelaxation:
    """The module's relaxation for one :class:`~relaxmpc.solvers.branch_bound.Quartic`: its fixed
    structure built once, the box-dependent McCormick rows per node."""

    def __init__(self, q):
        self.q = q
        n, T = q.n, len(q.w)
        pattern = np.any(np.abs(q.MtM) > 0, axis=0) | np.eye(n, dtype=bool)
        pattern = pattern | pattern.T
        iu, ju = np.nonzero(np.triu(pattern))
        self.iu, self.ju, self.p = iu, ju, len(iu)
        pidx = -np.ones((n, n), dtype=int)
        pidx[iu, ju] = pidx[ju, iu] = np.arange(self.p)
        # the forms f = G z + g: the inputs, then the increments (D z - d0)
        G = np.vstack([np.eye(n), q.D])
        self.G, self.kind = G, np.repeat([0, 1], n)
        support = [np.flatnonzero(G[a]) for a in range(2 * n)]
        pairs = [(a, b) for a in range(2 * n) for b in range(a, 2 * n)
                 if self.kind[a] == self.kind[b] and np.all(pattern[np.ix_(support[a], support[b])])]
        self.fa = np.array([a for a, _ in pairs])
        self.fb = np.array([b for _, b in pairs])
        self.square = self.fa == self.fb
        # the product f_a f_b in v: X part (pair column, exact integer coefficient), z part on the
        # union of the supports (G_a and G_b at that column)
        xr, xc, xv, zr, zc = [], [], [], [], []
        for r, (a, b) in enumerate(pairs):
            for i in support[a]:
                for j in support[b]:
                    xr.append(r)
                    xc.append(pidx[i, j])
                    xv.append(G[a, i] * G[b, j])
            for col in np.union1d(support[a], support[b]):
                zr.append(r)
                zc.append(col)
        self.xr, self.xc, self.xv = np.array(xr), np.array(xc), np.array(xv)
        self.zr, self.zc = np.array(zr), np.array(zc)
        self.n, self.T = n, T
        self.nv = n + self.p + T
        self._node_solver = None  # Clarabel on the node relaxation, its data updated per box
        self._solves, self._solve_seconds = 0, 0.0
        self._bound_solves, self._bound_seconds = 0, 0.0  # the tightening's solves

    # ------------------------------------------------------------------ data (float or exact)
    def data(self, exact: bool) -> dict:
        """The problem's arrays as floats, or as object arrays of exact rationals."""
        return self._exact_data if exact else self._float_data

    @cached_property
    def _float_data(self) -> dict:
        return self._build_data(lambda a: np.asarray(a, dtype=float))

    @cached_property
    def _exact_data(self) -> dict:
        return self._build_data(lambda a: _rational(np.asarray(a, dtype=float)))

    def _build_data(self, num) -> dict:
        q, n = self.q, self.n
        C, M, d2, w = num(q.C), num(q.M), num(q.d2), num(q.w)
        D, d0, rate = num(q.D), num(q.d0), num(q.rate)
        rho, mu = num(q.rho)[()], num(q.mu)[()]
        G = num(self.G)
        g = np.concatenate([num(np.zeros(n)), -d0])
        Mm = (M[:, :, self.iu] * M[:, :, self.ju]).sum(axis=1) * num(np.where(self.iu == self.ju, 1.0, 2.0))
        lin = 2 * np.einsum("tc,tci->ti", C, M)
        s0 = np.einsum("tc,tc->t", C, C) - d2
        small_integers = bool(np.all(q.D == np.round(q.D)) and np.abs(q.D).max() <= 1)
        DtD = num(q.D.T @ q.D) if small_integers else D.T @ D  # with entries 0 and ±1, exact in floats
        Pz = 2 * rho * DtD + 2 * mu * num(np.eye(n))
        qz = -2 * rho * (D.T @ d0)
        a, b = self.fa, self.fb
        Pc = g[a] * g[b]  # the product's constant
        # the product's z coefficients on the union of the supports: g_b G_a + g_a G_b
        Ga, Gb = G[a[self.zr], self.zc], G[b[self.zr], self.zc]
        Pz_vals = g[b[self.zr]] * Ga + g[a[self.zr]] * Gb
        return {"C": C, "M": M, "d2": d2, "w": w, "D": D, "d0": d0, "rate": rate, "rho": rho, "mu": mu,
                "G": G, "g": g, "Mm": Mm, "lin": lin, "s0": s0, "Pz": Pz, "qz": qz, "Pc": Pc, "Ga": Ga,
                "Gb": Gb, "Pz_vals": Pz_vals, "xv": num(self.xv), "const": rho * (d0 @ d0)}

    @cached_property
    def _residual_support(self):
        """The (residual, column) pairs where the residual rows' input and product coefficients
        are nonzero (the same in floats and in rationals): about a third of the dense rows."""
        data = self._float_data
        return np.nonzero(data["lin"]), np.nonzero(data["Mm"])

    # ------------------------------------------------------------------ the rows on a box
    def form_intervals(self, data: dict, lower, upper):
        """Each form's interval over the box (the increments' also within ±rate)."""
        G, g = data["G"], data["g"]
        low = np.minimum(G * lower, G * upper).sum(axis=1) + g
        high = np.maximum(G * lower, G * upper).sum(axis=1) + g
        n = self.n
        low[n:] = np.maximum(low[n:], -data["rate"])
        high[n:] = np.minimum(high[n:], data["rate"])
        return low, high

    def rows(self, data: dict, lower, upper):
        """The constraint rows ``A v + σ = b`` as triplets (row, column, value) and b, in the
        order: residual equalities (T), McCormick rows, rate rows (2n), box rows (2n), cones (3 per
        square); and the sizes of the blocks."""
        n, p, T = self.n, self.p, self.T
        low, high = self.form_intervals(data, lower, upper)
        a, b = self.fa, self.fb
        la, ua, lb, ub = low[a], high[a], low[b], high[b]
        rr, cc, vv, rhs = [], [], [], []
        # the residuals: s - lin z - Mm X = s0, on their structural nonzeros
        (lt, li), (mt, mi) = self._residual_support
        rr += [lt, mt, np.arange(T)]
        cc += [li, n + mi, n + p + np.arange(T)]
        vv += [-data["lin"][lt, li], -data["Mm"][mt, mi], _ones(T, data)]
        rhs.append(data["s0"])
        row = T
        # McCormick: sgn P - sgn (α f_a + β f_b) <= -sgn α β, on the squares only the upper side
        # (their lower side is the cone below)
        kinds = ((-1, lb, la), (-1, ub, ua), (1, ub, la), (1, lb, ua))
        for number, (sgn, alpha, beta) in enumerate(kinds):
            keep = np.ones(len(a), dtype=bool) if number == 2 else ~self.square
            ids = np.flatnonzero(keep)
            index = -np.ones(len(a), dtype=int)
            index[ids] = row + np.arange(len(ids))
            zsel = keep[self.zr]
            zr = self.zr[zsel]
            zval = sgn * (data["Pz_vals"][zsel] - alpha[zr] * data["Ga"][zsel] - beta[zr] * data["Gb"][zsel])
            xsel = keep[self.xr]
            rr += [index[zr], index[self.xr[xsel]]]
            cc += [self.zc[zsel], n + self.xc[xsel]]
            vv += [zval, sgn * data["xv"][xsel]]
            g = data["g"]
            rhs.append((-sgn) * (alpha * beta + data["Pc"] - alpha * g[a] - beta * g[b])[ids])
            row += len(ids)
        mccormick = row - T
        # rate rows: D z <= rate + d0, -D z <= rate - d0
        D = data["D"]
        dr, dc = np.nonzero(np.asarray(self.q.D != 0))
        rr += [row + dr, row + n + dr]
        cc += [dc, dc]
        vv += [D[dr, dc], -D[dr, dc]]
        rhs += [data["rate"] + data["d0"], data["rate"] - data["d0"]]
        row += 2 * n
        # the box rows (the solver's; their multipliers are dropped from the bound)
        one = _ones(n, data)
        rr += [row + np.arange(n), row + n + np.arange(n)]
        cc += [np.arange(n), np.arange(n)]
        vv += [one, -one]
        rhs += [np.asarray(upper, dtype=data["s0"].dtype), -np.asarray(lower, dtype=data["s0"].dtype)]
        row += 2 * n
        # cones: σ = (P + 1, 2 f, P - 1) for every square f² <= P
        sq = np.flatnonzero(self.square)
        k = len(sq)
        base = row + 3 * np.arange(k)
        where = -np.ones(len(a), dtype=int)
        where[sq] = np.arange(k)
        zsel, xsel = self.square[self.zr], self.square[self.xr]
        zr_, xr_ = where[self.zr[zsel]], where[self.xr[xsel]]
        pz, px = data["Pz_vals"][zsel], data["xv"][xsel]
        for offset in (0, 2):
            rr += [base[zr_] + offset, base[xr_] + offset]
            cc += [self.zc[zsel], n + self.xc[xsel]]
            vv += [-pz, -px]
        fz = data["Ga"][zsel]  # the form's own coefficients: G_a at the column
        rr.append(base[zr_] + 1)
        cc.append(self.zc[zsel])
        vv.append(-2 * fz)
        g = data["g"]
        cone_rhs = np.empty(3 * k, dtype=data["s0"].dtype)
        cone_rhs[0::3] = data["Pc"][sq] + 1
        cone_rhs[1::3] = 2 * g[a[sq]]
        cone_rhs[2::3] = data["Pc"][sq] - 1
        rhs.append(cone_rhs)
        row += 3 * k
        sizes = {"equal": T, "mccormick": mccormick, "rate": 2 * n, "box": 2 * n, "cones": k, "rows": row}
        return (np.concatenate(rr), np.concatenate(cc), np.concatenate(vv), np.concatenate(rhs), sizes)

    # ------------------------------------------------------------------ solve and bound
    def solve(self, lower, upper) -> LiftedNode | None:
        """Clarabel on the box's relaxation, then its weak-duality bound (:func:`relaxed_bound`)."""
        import clarabel
        import scipy.sparse as sp

        data = self.data(False)
        rr, cc, vv, b, sizes = self.rows(data, lower, upper)
        A = sp.csc_matrix((vv.astype(float), (rr, cc)), shape=(sizes["rows"], self.nv))
        A.sum_duplicates()  # the same pattern on every box (zeros kept): one solver, updated in place
        started = time.perf_counter()
        if self._node_solver is None:
            cones = [clarabel.ZeroConeT(sizes["equal"]),
                     clarabel.NonnegativeConeT(sizes["mccormick"] + sizes["rate"] + sizes["box"])]
            cones += [clarabel.SecondOrderConeT(3)] * sizes["cones"]
            P, qv = self._objective
            self._node_solver = clarabel.DefaultSolver(P, qv, A, b.astype(float), cones, _clarabel_settings())
        else:
            self._node_solver.update(A=A.data, b=b.astype(float))
        solution = self._node_solver.solve()
        self._solves += 1
        self._solve_seconds += time.perf_counter() - started
        y, v = np.array(solution.z, dtype=float), np.array(solution.x, dtype=float)
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(v))):
            return None
        y = project_multipliers(y, sizes)
        point = np.clip(v[:self.n], lower, upper)
        bound, reduced, scale = relaxed_bound(self, data, lower, upper, y, point, (rr, cc, vv, b, sizes))
        return LiftedNode(bound, point, reduced, y, np.array(lower, float), np.array(upper, float),
                          str(solution.status), scale)

    @property
    def mean_solve_time(self) -> float:
        """Seconds per relaxation solve so far (inf before the first)."""
        return self._solve_seconds / self._solves if self._solves else math.inf

    @property
    def round_time(self) -> float:
        """Expected seconds of one :meth:`tighten` round of 2n solves: from the tightening's own
        solves once one has run, else four times the relaxation's (its solves carry the cutoff's
        cone: 1.6 times as long at N = 3, up to 10 times at N = 5)."""
        if self._bound_solves:
            return 2 * self.n * self._bound_seconds / self._bound_solves
        return 2 * self.n * 4 * self.mean_solve_time

    @cached_property
    def _objective(self):
        import scipy.sparse as sp

        data, p, T = self.data(False), self.p, self.T
        P = sp.block_diag([sp.csc_matrix(data["Pz"]), sp.csc_matrix((p, p)), sp.diags(2 * data["w"])], format="csc")
        qv = np.concatenate([data["qz"], np.zeros(p + T)])
        return sp.triu(P, format="csc"), qv

    def tighten(self, lower, upper, cutoff: float, stop_at: float = math.inf):
        """Optimization-based bound tightening: each input's least and largest value over the
        relaxation with ``J <= cutoff`` (a second-order cone on its objective), each a bound by weak
        duality from Clarabel's multipliers (valid however well it solved) with a margin far above
        its rounding; each input's new interval enters the McCormick rows of the next. ``(lower,
        upper)`` tightened (as far as it got by ``stop_at``, a ``time.perf_counter()`` time), or
        None when the relaxation proves that no point of the box has ``J <= cutoff``."""
        import clarabel
        import scipy.sparse as sp

        data, n = self.data(False), self.n
        new_lower, new_upper = np.array(lower, float), np.array(upper, float)
        A, b, cones, sizes, m = self._with_cutoff(data, new_lower, new_upper, cutoff)
        # a looser stop than the node solves' (a fifth fewer iterations): each end is a weak-duality
        # bound whatever the accuracy, and a tightening needs no more than a few digits
        solver = clarabel.DefaultSolver(sp.csc_matrix((self.nv, self.nv)), np.zeros(self.nv), A, b, cones,
                                        _clarabel_settings(OBBT_TOL))
        v_low, v_high = self._lifted_box(data, new_lower, new_upper)
        A_t = A.T.tocsr()
        # an end some solve's relaxed point already reaches cannot move: its solve is skipped
        reached = np.zeros((n, 2), dtype=bool)
        for i in range(n):
            if self._bound_solves and time.perf_counter() + 2 * self._bound_seconds / self._bound_solves >= stop_at:
                break  # the next input's two solves would not finish in time
            if reached[i].all():
                continue
            if i:  # the rows on the box as tightened so far (same pattern, new values)
                A, b, *_ = self._with_cutoff(data, new_lower, new_upper, cutoff)
                solver.update(A=A.data, b=b)
                v_low, v_high = self._lifted_box(data, new_lower, new_upper)
                A_t = A.T.tocsr()
            for side, sense in enumerate((1.0, -1.0)):
                if reached[i, side]:
                    continue
                c = np.zeros(self.nv)
                c[i] = sense
                solver.update(q=c)
                started = time.perf_counter()
                solution = solver.solve()
                self._bound_solves += 1
                self._bound_seconds += time.perf_counter() - started
                y = np.array(solution.z, dtype=float)
                if not np.all(np.isfinite(y)):
                    continue
                infeasible = str(solution.status) in ("PrimalInfeasible", "AlmostPrimalInfeasible")
                y = _into_cones(y, sizes, m)
                reduced = (0.0 if infeasible else c) + A_t @ y
                terms = np.minimum(reduced * v_low, reduced * v_high)
                value = float(terms.sum() - b @ y)
                margin = 1e-12 * float(np.abs(terms).sum() + np.abs(b * y).sum()) + 1e-12
                if infeasible:
                    if value > margin:
                        return None  # a certificate that the box holds no point with J <= cutoff
                    continue
                value -= margin
                point = np.array(solution.x[:n], dtype=float)
                slack = OBBT_REACHED * (new_upper - new_lower)
                reached[:, 0] |= point <= new_lower + slack
                reached[:, 1] |= point >= new_upper - slack
                if sense > 0:
                    new_lower[i] = max(new_lower[i], value)
                else:
                    new_upper[i] = min(new_upper[i], -value)
            if new_lower[i] > new_upper[i]:
                return None
        return new_lower, new_upper

    def _with_cutoff(self, data, lower, upper, cutoff: float):
        """The relaxation's rows on the box and the cutoff ``J <= cutoff`` as a last cone:
        ``½ zᵀ Pz z + qzᵀ z + Σ w s² + const <= cutoff`` as ``||(Lᵀz/√2, √w s, (u - 1)/2)|| <= (u + 1)/2``
        with ``u = cutoff - const - qzᵀ z``: ``(A, b, cones, sizes, size of the last cone)``."""
        import clarabel
        import scipy.sparse as sp

        n, T, p = self.n, self.T, self.p
        rr, cc, vv, b, sizes = self.rows(data, lower, upper)
        room = cutoff - float(data["const"])
        base = sizes["rows"]
        m = 2 + n + T
        cone_r = [np.full(n, base), base + 1 + np.repeat(np.arange(n), n), base + 1 + n + np.arange(T),
                  np.full(n, base + m - 1)]
        cone_c = [np.arange(n), np.tile(np.arange(n), n), n + p + np.arange(T), np.arange(n)]
        cone_v = [data["qz"] / 2, -(self._cholesky.T / math.sqrt(2)).reshape(-1), -np.sqrt(data["w"]),
                  data["qz"] / 2]
        b_cone = np.zeros(m)
        b_cone[0], b_cone[-1] = (room + 1) / 2, (room - 1) / 2
        A = sp.csc_matrix((np.concatenate([vv, *cone_v]).astype(float),
                           (np.concatenate([rr, *cone_r]), np.concatenate([cc, *cone_c]))), shape=(base + m, self.nv))
        A.sum_duplicates()
        cones = [clarabel.ZeroConeT(sizes["equal"]),
                 clarabel.NonnegativeConeT(sizes["mccormick"] + sizes["rate"] + sizes["box"])]
        cones += [clarabel.SecondOrderConeT(3)] * sizes["cones"] + [clarabel.SecondOrderConeT(m)]
        return A, np.concatenate([b, b_cone]).astype(float), cones, sizes, m

    @cached_property
    def _cholesky(self):
        return np.linalg.cholesky(self.data(False)["Pz"])

    def _lifted_box(self, data, lower, upper):
        """The box B of the lifted points (z, z zᵀ, s(z)) of the box: inputs, products, residuals."""
        x_low, x_high = product_intervals(self, lower, upper)
        s_low, s_high = residual_intervals(data, lower, upper)
        return np.concatenate([lower, x_low, s_low]), np.concatenate([upper, x_high, s_high])

    def exact_bound(self, node: LiftedNode) -> Rational:
        """The node's bound recomputed in rational arithmetic from the same box, multipliers and
        point (the multipliers moved into the dual cone exactly)."""
        data = self.data(True)
        lower, upper = _rational(node.lower), _rational(node.upper)
        rows = self.rows(data, lower, upper)
        y = exact_multipliers(node.y, rows[4])
        value, _, _ = relaxed_bound(self, data, lower, upper, y, _rational(node.point), rows)
        return exactly(value)


def project_multipliers(y, sizes):
    """The multipliers moved into the dual cone: the inequalities' clipped at 0, each cone's first
    entry raised to the norm of the other two; the box rows' set to 0 (the bound's minimum over the
    box takes their place)."""
    y = y.copy()
    start = sizes["equal"]
    linear = sizes["mccormick"] + sizes["rate"] + sizes["box"]
    y[start:start + linear] = np.maximum(y[start:start + linear], 0.0)
    box = start + sizes["mccormick"] + sizes["rate"]
    y[box:box + sizes["box"]] = 0.0
    cone = y[start + linear:].reshape(-1, 3)
    cone[:, 0] = np.maximum(cone[:, 0], np.hypot(cone[:, 1], cone[:, 2]))
    y[start + linear:] = cone.reshape(-1)
    return y


def _into_cones(y, sizes, last: int):
    """:func:`project_multipliers`, and the last cone of size ``last`` (the cutoff's) too."""
    head = len(y) - last
    out = project_multipliers(y[:head], sizes)
    tail = y[head:].copy()
    tail[0] = max(tail[0], float(np.linalg.norm(tail[1:])))
    return np.concatenate([out, tail])


def exact_multipliers(y, sizes):
    """:func:`project_multipliers` in rational arithmetic: each cone's first entry raised until its
    square is at least the sum of the others' squares, exactly."""
    out = _rational(y)
    start = sizes["equal"] + sizes["mccormick"] + sizes["rate"] + sizes["box"]
    for i in range(sizes["cones"]):
        a, b, c = out[start + 3 * i: start + 3 * i + 3]
        if a < 0 or a * a < b * b + c * c:
            out[start + 3 * i] = abs(b) + abs(c)  # >= the norm; a float cone projection can fall short
    return out


def relaxed_bound(relaxation: LiftedRelaxation, data: dict, lower, upper, y, point, rows):
    """``min over B of f(v) + yᵀ(A v - b)`` (the module docstring), with the inputs' quadratic
    bounded by its tangent at ``point``: the bound, the inputs' reduced costs (the tangent's slope)
    and the magnitude of its parts. Works on floats or on exact rationals alike."""
    rr, cc, vv, b, sizes = rows
    n, p, T = relaxation.n, relaxation.p, relaxation.T
    exact = data["s0"].dtype == object
    zero = Rational(0) if exact else 0.0
    c = np.empty(relaxation.nv, dtype=object if exact else float)
    c[:] = zero
    c[:n] = data["qz"]
    np.add.at(c, cc, vv * y[rr])  # c = q + Aᵀ y
    cz, cx, cs = c[:n], c[n:n + p], c[n + p:]
    # the inputs: ½ zᵀ Pz z + czᵀ z >= its tangent at the point, whose least value on the box is a sum
    Pz = data["Pz"]
    gradient = Pz @ point + cz
    at_point = point @ Pz @ point / 2 + cz @ point
    zpart = at_point - gradient @ point + np.minimum(gradient * lower, gradient * upper).sum()
    # the products: linear over their intervals
    x_low, x_high = product_intervals(relaxation, lower, upper)
    xpart = np.minimum(cx * x_low, cx * x_high).sum()
    # the residuals: w s² + c s over each residual's interval (closed form)
    s_low, s_high = residual_intervals(data, lower, upper)
    w = data["w"]
    spart = zero
    for t in range(T):
        if w[t] > 0:
            s = min(max(-cs[t] / (2 * w[t]), s_low[t]), s_high[t])
            spart += w[t] * s * s + cs[t] * s
        else:
            spart += min(cs[t] * s_low[t], cs[t] * s_high[t])
    value = zpart + xpart + spart - b @ y + data["const"]
    if exact:
        return value, gradient, None
    reach = np.maximum(np.abs(lower), np.abs(upper))
    scale = float(abs(at_point) + np.abs(gradient * point).sum() + np.abs(gradient * reach).sum()
                  + np.abs(cx * np.maximum(np.abs(x_low), np.abs(x_high))).sum() + np.abs(cs * s_high).sum()
                  + np.abs(cs * s_low).sum() + np.abs(w * np.maximum(s_low ** 2, s_high ** 2)).sum()
                  + np.abs(b * y).sum() + abs(data["const"]))
    return (float(value) if math.isfinite(value) else -math.inf), gradient, scale


def product_intervals(relaxation: LiftedRelaxation, lower, upper):
    """Each product's interval over the box (a square's from 0 when its interval straddles 0)."""
    il, jl, iu, ju = lower[relaxation.iu], lower[relaxation.ju], upper[relaxation.iu], upper[relaxation.ju]
    corners = np.array([il * jl, il * ju, iu * jl, iu * ju])
    x_low, x_high = corners.min(axis=0), corners.max(axis=0)
    diagonal = relaxation.iu == relaxation.ju
    zero = Rational(0) if lower.dtype == object else 0.0
    square_low = np.where((il <= 0) & (iu >= 0), zero, np.minimum(il * il, iu * iu))
    return np.where(diagonal, square_low, x_low), x_high


def residual_intervals(data: dict, lower, upper):
    """Each residual's interval over the box: the edge vector's box, then its nearest and farthest
    points from the origin."""
    C, M = data["C"], data["M"]
    low = C + np.minimum(M * lower, M * upper).sum(axis=2)
    high = C + np.maximum(M * lower, M * upper).sum(axis=2)
    exact = data["s0"].dtype == object
    zero = Rational(0) if exact else 0.0
    near = np.where(low > 0, low, np.where(high < 0, -high, zero))
    far = np.maximum(np.abs(low), np.abs(high))
    s_low = (near * near).sum(axis=1) - data["d2"]
    s_high = (far * far).sum(axis=1) - data["d2"]
    if not exact:  # outward by more than the rounding of the sums above
        s_low = s_low - 1e-12 * (1 + np.abs(s_low) + np.abs(data["d2"]))
        s_high = s_high + 1e-12 * (1 + np.abs(s_high) + np.abs(data["d2"]))
    return s_low, s_high


def reduced_cost_box(node: LiftedNode, cutoff: float):
    """The node's box tightened by its reduced costs: every z of the box with ``J(z) <= cutoff``
    keeps ``LB + slope_i (z_i - z_i's best end) <= cutoff`` (the bound's tangent is linear per input),
    with a margin far above the bound's rounding."""
    spare = cutoff - node.bound + 1e-9 * (1 + abs(cutoff)) + 1e-12 * node.scale
    lower, upper = node.lower.copy(), node.upper.copy()
    if not (math.isfinite(spare) and spare >= 0):
        return lower, upper
    slope = node.reduced
    with np.errstate(divide="ignore"):
        reach = spare / np.abs(slope)
    upper = np.where(slope > 0, np.minimum(upper, lower + reach), upper)
    lower = np.where(slope < 0, np.maximum(lower, upper - reach), lower)
    return lower, upper


def _clarabel_settings(tolerance: float | None = None):
    """Clarabel's settings for the relaxation's solves: quiet, at most 60 iterations, one thread
    (the branch and bound is serial), no presolve and zeros kept (a solver's data is updated in
    place, with the same pattern), no iterative refinement of the KKT solves; ``tolerance``
    replaces its gap and feasibility stops.

    The refinement is off because every bound is one of weak duality from whatever multipliers
    the solver returns, so a solve needs only to be good, not refined. Measured on the same
    relaxations in one process, it took 40 % of each iteration (N = 3 tightening solve: 0.50 ->
    0.33 ms an iteration, 15.4 -> 13.7 iterations; N = 5 node solve: 2.3 -> 1.4 ms, 14.5
    iterations either way, the same objective to ten digits)."""
    import clarabel

    settings = clarabel.DefaultSettings()
    settings.verbose, settings.max_iter, settings.max_threads = False, 60, 1
    settings.presolve_enable, settings.input_sparse_dropzeros = False, False
    settings.iterative_refinement_enable = False
    if tolerance is not None:
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
    return settings


def exactly(value) -> Rational:
    """``value``, checked to be an exact rational: a float that slips into an exact computation turns
    its result into a float or a ``gmpy2.mpfr``, an error here rather than an inexact "exact" bound."""
    if not isinstance(value, Rational):
        raise TypeError(f"an exact bound came out as {type(value).__name__}, not a rational")
    return value


def _ones(k: int, data: dict):
    return np.array([Rational(1)] * k, dtype=object) if data["s0"].dtype == object else np.ones(k)


def _rational(a):
    a = np.asarray(a)
    if a.dtype == object:
        return a
    out = np.empty(a.shape, dtype=object)
    out.flat[:] = [Rational(float(v)) for v in a.flat]
    return out
