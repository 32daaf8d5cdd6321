"""relaxmpc's own global method: spatial branch and bound over the inputs of the distance MPC
(SPEC §3), with convex underestimators as node bounds and SCP as the primal heuristic.

The objective is a quartic of the inputs z (box ``l <= z <= u``, rate rows ``|D z - d0| <= rate``)::

    J(z) = Σ_t w_t s_t(z)² + ρ ||D z - d0||² + μ ||z||²,   s_t = ||x_t||² - d_t²,   x_t = c_t + M_t z,

one residual ``t`` per edge and predicted step. Per node (a box of inputs):

1. **Bound tightening** by interval propagation (:meth:`Quartic.tighten`): the rate rows, and the
   incumbent's cutoff: each residual's share of J (``w s_t² <= J_best - Σ_{t' != t} min w s_t'²``)
   bounds its edge vector to an annulus, whose bounding box tightens the inputs through the
   affine map. A box left empty is closed.
2. **A convex underestimator** g <= J on the box (:func:`underestimator`). On the box the edge
   vectors lie in intervals ``lo_t <= x_t <= hi_t``; the residual's Hessian,
   ``8 w (M_tᵀ x_t)(M_tᵀ x_t)ᵀ + 4 w s_t M_tᵀ M_t``, is at least ``4 w s_lo M_tᵀ M_t``. Per residual
   with ``s_lo < 0``, the cheaper (by its largest error on the box) of

   - the αBB term built from the bound-factor products of its coordinates, which are ``<= 0`` on
     the box: ``w s_t² + a_t Σ_i (x_ti - lo_ti)(x_ti - hi_ti)`` with ``a_t = 2 w (-s_lo)``, convex
     (error at most ``a_t Σ_i (hi_ti - lo_ti)² / 4``), and
   - the secant term ``w (s_t)⁺² + w (d_t² - σ_t)⁺²`` with ``σ_t`` the box's secant of
     ``||x_t||²`` (a linear overestimator): convex, never below zero;

   and J's own term where ``s_lo >= 0``. The *local certificate* replaces all of them by J itself:
   J's Hessian is at least ``R + Σ_t 4 w v̂_t v̂_tᵀ + 4 w (s_lo - 2 r_t²) M_tᵀ M_t`` on the box
   (``v̂_t = M_tᵀ x̂_t`` at the box's centre, ``r_t`` the half-diagonal of the edge vector's box,
   ``R`` the quadratic part's Hessian); when that matrix is positive definite (eigenvalue test with
   a margin of :data:`PSD_MARGIN` of its largest entry), J is convex on the box, the box holds one
   minimum, and the node's bound is J's own minimum there.
3. **The node's bound**: weak duality for ``min g`` over the box and the rate rows, at any point
   ``ẑ`` of the box and any row multipliers ``ν`` (convexity of g, then the box's closed-form
   minimum of a linear function)::

       LB = g(ẑ) - ∇g(ẑ)ᵀ ẑ - νᵀ d0 - |ν|ᵀ rate + Σ_j min(q_j l_j, q_j u_j),   q = ∇g(ẑ) + Dᵀ ν,

   valid however well ``ẑ, ν`` solve the convex problem (they come from a few Newton steps, each a
   QP by DAQP), and floored at 0 (J is a sum of squares with nonnegative weights).
4. **The lifted bound** (:mod:`relaxmpc.solvers.lifted`, ``lifted=True``): the relaxation in the space
   of the inputs' products (McCormick on the products of the inputs and of the rate rows, the
   squares' cones), whose products every residual shares; the node's bound is the larger of the two,
   and the lifted bound's reduced costs tighten the box its children split. This is what lets the
   search close: at the paper's t = 0 its root bound is 47.98 of J = 49.0153 where the per-residual
   bound is 0, and the proof takes about 60 nodes instead of about 30 s.
5. **Optimization-based bound tightening** (``obbt_rounds``): before a node is split, each input's
   range over the lifted relaxation with ``J <= J_best`` (:meth:`~relaxmpc.solvers.lifted.LiftedRelaxation.tighten`), in
   rounds while a round shrinks the box by a fifth, when a round is cheap (under a quarter of the
   time left and under :data:`OBBT_CHEAP_NODES` node solves), or fits in the time left and the
   node's bound is more than :data:`OBBT_WIDE_GAP` below J (``_worth_tightening``). On a steady
   closed-loop sample, where J is nearly flat along one direction (the formation turning about the
   leader), this shrinks the whole box around the optimum and certifies it in 2-6 nodes where
   branching alone left the bound at 0 after 20 000.

The search is best-first, branching on the input whose interval contributes most to the
underestimation (split at the node's minimizer when it is inside the middle 60 %, else at the
midpoint); SCP (three starts) runs at the root and ``scp-local`` from every node minimizer that
improves the incumbent. It stops when the incumbent's J is within the gap of the smallest open
bound, ``J - LB <= gap |J|`` or ``J - LB <= abs_gap``
(:func:`~relaxmpc.relaxations.result.certifies`). With ``exact=True`` (the default) the bound of
every node within :data:`EXACT_MARGIN` of the answer's bound is recomputed in rational arithmetic
from the same ``ẑ, ν`` (intervals, αBB weights, residuals, gradient and box minimum all exact), or,
where the lifted bound decides, from its multipliers
(:meth:`~relaxmpc.solvers.lifted.LiftedRelaxation.exact_bound`): the reported bound is then exact.
The floating-point steps that remain are the local certificate's eigenvalue test and the bound
tightening (interval propagation, reduced costs, optimization-based), each with a margin far above
its rounding.

Measured (``benchmarks/certify/``, 10 s, one thread): all 400 samples of the two Table II closed
loops proven (median 1.7 s CPU, at most 5.4 s), the paper's t = 0 problem in 0.41-0.44 s (Gurobi
0.33-0.36 s), the five-robot t = 0 in 6.8 s (Gurobi 2.0 s), in a slow period of the machine (its
speed varies about twofold in a day); 32 of the five-robot loop's 200 samples within 10 s each in
a fast period, before the relaxation's solves dropped Clarabel's iterative refinement.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..relaxations.result import CERTIFY_ABS_GAP, CERTIFY_GAP, certifies, relative_gap
from .lifted import LiftedNode, LiftedRelaxation, Rational, exactly, reduced_cost_box
from .result import SolveResult


@dataclass(frozen=True)
class BranchBoundSettings:
    """Settings of the ``global`` method (:func:`relaxmpc.certify`).

    Attributes
    ----------
    gap : float
        Relative gap to prove, ``J - LB <= gap |J|`` (default 1e-4).
    abs_gap : float
        Absolute gap that also proves, ``J - LB <= abs_gap`` (default 1e-6).
    time_limit : float
        Seconds (default 60); ``time_limit`` status with the bound reached when it runs out.
    max_nodes : int
        Node limit (default 200000); ``max_iterations`` status when reached.
    exact : bool
        Recompute the closed leaves' bounds in rational arithmetic (default True).
    heuristic : str
        The primal method run from promising nodes' relaxation minimizers (default ``"scp-local"``).
    root_heuristic : str
        The primal method run from the start (and the given incumbent) before branching (default
        ``"scp"``, its three starts).
    newton_steps : int
        Newton steps on a node's convex underestimator (default 12).
    lifted : bool
        Also bound every node by the relaxation in the space of the inputs' products
        (:mod:`relaxmpc.solvers.lifted`) and tighten its box by that bound's reduced costs (default
        True; False leaves the per-residual underestimators alone, for comparison).
    obbt_rounds : int
        Most rounds of optimization-based bound tightening per node before it is split (default
        12; 0 turns it off; it needs ``lifted``).
    """

    gap: float = CERTIFY_GAP
    abs_gap: float = CERTIFY_ABS_GAP
    time_limit: float = 60.0
    max_nodes: int = 200_000
    exact: bool = True
    heuristic: str = "scp-local"
    root_heuristic: str = "scp"
    newton_steps: int = 12
    lifted: bool = True
    obbt_rounds: int = 12


# ---------------------------------------------------------------------------- the quartic
class Quartic:
    """The distance MPC's J as arrays (one residual per edge and predicted step) with its
    interval bounds, bound tightening and the node underestimators of the module docstring."""

    def __init__(self, problem):
        from .global_ import qcqp_of

        data = qcqp_of(problem, tail=False)
        self.lower, self.upper = data.lower.copy(), data.upper.copy()
        self.D, self.d0, self.rate = data.D, data.d0, data.rate
        self.rho, self.mu = float(data.rate_weight), float(data.magnitude_weight)
        self.C = np.array([h[0] for h in data.head], dtype=float)  # (T, 2)
        self.M = np.array([h[1] for h in data.head], dtype=float)  # (T, 2, n)
        self.d2 = np.array([h[2] for h in data.head], dtype=float)
        self.w = np.array([h[3] for h in data.head], dtype=float)
        self.n = len(self.lower)
        self.MtM = np.einsum("tin,tim->tnm", self.M, self.M)
        self.R = 2 * self.rho * self.D.T @ self.D + 2 * self.mu * np.eye(self.n)  # Hessian of the quadratic part
        self.absM = np.abs(self.M)
        T = len(self.w)
        # the rows interval propagation reads, rows @ z + offset: the rate increments, then the edge vectors
        self.rows = np.vstack([self.D, self.M.reshape(2 * T, self.n)])
        self.abs_rows = np.abs(self.rows)
        self.offset = np.concatenate([-self.d0, self.C.reshape(-1)])

    def objective(self, z) -> float:
        """J at z (checked against the problem's own objective in the tests)."""
        x = self.C + self.M @ z
        s = np.einsum("ti,ti->t", x, x) - self.d2
        inc = self.D @ z - self.d0
        return float(self.w @ (s * s) + self.rho * inc @ inc + self.mu * z @ z)

    def tighten(self, lower, upper, cutoff: float = math.inf, passes: int = 20):
        """The box tightened by interval propagation, or None when it holds no point of the
        feasible set with ``J <= cutoff``: the rate rows, and with a finite cutoff every residual's
        share of it (``w s_t² <= cutoff - Σ_{t' != t} min w s_t'²``), which bounds each edge
        vector to an annulus and, through its bounding box, the inputs."""
        n, T = self.n, len(self.w)
        rows, offset = self.rows, self.offset
        row_lo = np.concatenate([-self.rate, np.full(2 * T, -np.inf)])
        row_hi = np.concatenate([self.rate, np.full(2 * T, np.inf)])
        lower, upper = lower.copy(), upper.copy()
        for _ in range(passes):
            before = float(np.sum(upper - lower))
            if math.isfinite(cutoff):
                mid, rad = (lower + upper) / 2, (upper - lower) / 2
                centre, reach = rows @ mid + offset, self.abs_rows @ rad
                lo, hi = centre - reach, centre + reach  # rate increments, then the edge vectors
                near, far = _nearest_zero(lo, hi), np.maximum(np.abs(lo), np.abs(hi))
                xs_near, xs_far = near[n:].reshape(T, 2) ** 2, far[n:].reshape(T, 2) ** 2
                s_lo = xs_near.sum(axis=1) - self.d2
                s_hi = xs_far.sum(axis=1) - self.d2
                gap = _nearest_zero(s_lo, s_hi)
                least = self.w * gap * gap  # each residual's least value on the box
                quad = self.rho * near[:n] @ near[:n] + self.mu * float(np.sum(_nearest_zero(lower, upper) ** 2))
                spare = cutoff * (1 + 1e-9) + 1e-12 - (least.sum() + quad)
                if spare < 0:
                    return None
                e = np.sqrt((spare + least) / self.w)  # |s_t| <= e_t
                outer = self.d2 + e
                inner = self.d2 - e
                bx = np.sqrt(np.maximum(outer[:, None] - xs_near[:, ::-1], 0.0))  # |x_i| <= bx
                x_lo, x_hi = lo[n:].reshape(T, 2), hi[n:].reshape(T, 2)
                x_lo, x_hi = np.maximum(x_lo, -bx), np.minimum(x_hi, bx)
                m = inner[:, None] - xs_far[:, ::-1]  # x_i² >= m where m > 0
                root = np.sqrt(np.maximum(m, 0.0))
                cut = m > 0
                no_neg = cut & (x_lo > -root)
                no_pos = cut & (x_hi < root)
                if np.any(x_lo > x_hi) or np.any(no_neg & no_pos):
                    return None
                x_lo = np.where(no_neg, np.maximum(x_lo, root), x_lo)
                x_hi = np.where(no_pos, np.minimum(x_hi, -root), x_hi)
                row_lo[n:] = x_lo.reshape(-1) - 1e-12 * (1 + np.abs(x_lo.reshape(-1)))
                row_hi[n:] = x_hi.reshape(-1) + 1e-12 * (1 + np.abs(x_hi.reshape(-1)))
            low_part, high_part = np.minimum(rows * lower, rows * upper), np.maximum(rows * lower, rows * upper)
            rest_low = low_part.sum(axis=1)[:, None] - low_part  # (rows, n): the row without variable j
            rest_high = high_part.sum(axis=1)[:, None] - high_part
            with np.errstate(divide="ignore", invalid="ignore"):
                a = (row_lo[:, None] - offset[:, None] - rest_high) / rows
                b = (row_hi[:, None] - offset[:, None] - rest_low) / rows
            new_low = np.where(rows > 0, a, np.where(rows < 0, b, -np.inf)).max(axis=0)
            new_high = np.where(rows > 0, b, np.where(rows < 0, a, np.inf)).min(axis=0)
            new_low -= 1e-12 * (1 + np.abs(new_low))  # outward by more than the rounding above
            new_high += 1e-12 * (1 + np.abs(new_high))
            lower, upper = np.maximum(lower, new_low), np.minimum(upper, new_high)
            if np.any(lower > upper):
                return None
            if before - float(np.sum(upper - lower)) <= 1e-3 * before:
                break
        return lower, upper

    @cached_property
    def rational(self) -> dict:
        """The problem's data as exact rationals (sparse rows of M and D), for :func:`exact_bound`."""
        F = Rational
        return {"C": [[F(v) for v in c] for c in self.C], "d2": [F(v) for v in self.d2],
                "w": [F(v) for v in self.w],
                "M": [[{j: F(m[i, j]) for j in np.flatnonzero(m[i])} for i in range(2)] for m in self.M],
                "D": [{j: F(self.D[r, j]) for j in np.flatnonzero(self.D[r])} for r in range(self.n)],
                "d0": [F(v) for v in self.d0], "rate": [F(v) for v in self.rate], "rho": F(self.rho),
                "mu": F(self.mu)}

    def intervals(self, lower, upper):
        """``lo, hi`` (T, 2) of the edge vectors and ``s_lo, s_hi`` (T,) over the box."""
        mid, rad = (lower + upper) / 2, (upper - lower) / 2
        centre = self.C + self.M @ mid
        reach = self.absM @ rad
        lo, hi = centre - reach, centre + reach
        lo -= 1e-12 * (1 + np.abs(lo))  # outward by more than the rounding of the sums above
        hi += 1e-12 * (1 + np.abs(hi))
        near, far = _nearest_zero(lo, hi), np.maximum(np.abs(lo), np.abs(hi))
        return lo, hi, np.einsum("ti,ti->t", near, near) - self.d2, np.einsum("ti,ti->t", far, far) - self.d2


def _nearest_zero(lo, hi):
    """The smallest ``|v|`` over each interval ``[lo, hi]``."""
    return np.where(lo > 0, lo, np.where(hi < 0, -hi, 0.0))


@dataclass
class Under:
    """A convex underestimator of J on a box: per residual, J's own term when it is convex there
    (``s_lo >= 0``), the bound-factor (αBB) term with weight ``a``, or the secant term
    (``secant``); ``convex`` when J itself is proven convex on the box (then every term is J's)."""

    lo: np.ndarray
    hi: np.ndarray
    a: np.ndarray
    secant: np.ndarray
    convex: bool
    error: np.ndarray  # per residual, the largest underestimation on the box


def underestimator(q: Quartic, lower, upper) -> Under:
    """The node's underestimator: J itself when the local certificate proves J convex on the box,
    else per residual J's term (``s_lo >= 0``), the αBB term or the secant term, whichever has the
    smaller largest error on the box."""
    lo, hi, s_lo, s_hi = q.intervals(lower, upper)
    T = len(q.w)
    zero, none = np.zeros(T), np.zeros(T, dtype=bool)
    if not np.any(s_lo < 0):
        return Under(lo, hi, zero, none, True, zero)
    # the local certificate: H_J >= R + Σ 4w v̂v̂ᵀ + 4w (s_lo - 2 r²) MᵀM on the box (module docstring)
    centre = (lo + hi) / 2
    v = np.einsum("tin,ti->tn", q.M, centre)
    r2 = (((hi - lo) / 2) ** 2).sum(axis=1)
    bound = q.R + (v.T * (4 * q.w)) @ v + np.einsum("t,tnm->nm", 4 * q.w * np.minimum(0.0, s_lo - 2 * r2), q.MtM)
    if np.linalg.eigvalsh(bound)[0] >= PSD_MARGIN * max(1.0, float(np.abs(bound).max())):
        return Under(lo, hi, zero, none, True, zero)
    delta = (((hi - lo) ** 2) / 4).sum(axis=1)
    negative = np.maximum(0.0, -s_lo)
    alpha_error = 2 * q.w * negative * delta
    secant_error = q.w * np.where(s_lo < 0, np.maximum(np.minimum(-s_lo, np.maximum(s_hi, 0.0)),
                                                       np.maximum(s_hi - s_lo, 0.0) / 2) ** 2, 0.0)
    secant = (s_lo < 0) & (secant_error < alpha_error)
    a = np.where(secant | (s_lo >= 0), 0.0, 2 * q.w * negative)
    return Under(lo, hi, a, secant, False, np.where(secant, secant_error, np.where(s_lo < 0, alpha_error, 0.0)))


PSD_MARGIN = 1e-9  # the local certificate's eigenvalue margin, relative to the largest entry
EXACT_GRACE = 0.1  # the exact recomputation may overrun the time limit by this fraction of it
EXACT_MARGIN = 1e-6  # nodes whose bound is within this (relative) of the answer's are recomputed exactly


def under_value(q: Quartic, u: Under, z, derivatives: bool = True):
    """g, ∇g and a (generalized) Hessian of the underestimator ``u`` at z."""
    x = q.C + q.M @ z
    s = np.einsum("ti,ti->t", x, x) - q.d2
    inc = q.D @ z - q.d0
    sec = u.secant
    # secant terms: w (s)_+² + w (d² - σ)_+², σ = Σ_i (lo_i + hi_i) x_i - lo_i hi_i
    slope = u.lo + u.hi
    sigma = np.einsum("ti,ti->t", slope, x) - np.einsum("ti,ti->t", u.lo, u.hi)
    over, short = np.maximum(s, 0.0), np.maximum(q.d2 - sigma, 0.0)
    own = np.where(sec, over * over + short * short, s * s)
    g = q.w @ own + u.a @ np.einsum("ti,ti->t", x - u.lo, x - u.hi) + q.rho * inc @ inc + q.mu * z @ z
    if not derivatives:
        return float(g), None, None
    Mx = np.einsum("tin,ti->tn", q.M, x)
    Ms = np.einsum("tin,ti->tn", q.M, slope)
    s_eff = np.where(sec, over, s)
    grad = (4 * q.w * s_eff) @ Mx - (2 * q.w * np.where(sec, short, 0.0)) @ Ms \
        + np.einsum("t,tin,ti->n", u.a, q.M, 2 * x - u.lo - u.hi) + 2 * q.rho * q.D.T @ inc + 2 * q.mu * z
    gn = 8 * q.w * np.where(sec, s > 0, 1.0)
    hess = (Mx.T * gn) @ Mx + (Ms.T * (2 * q.w * (sec & (short > 0)))) @ Ms \
        + np.einsum("t,tnm->nm", 4 * q.w * s_eff + 2 * u.a, q.MtM) + q.R
    return float(g), grad, hess


# ---------------------------------------------------------------------------- a node
@dataclass
class Node:
    lower: np.ndarray
    upper: np.ndarray
    bound: float = -math.inf
    point: np.ndarray | None = None  # the underestimator's approximate minimizer (feasible)
    nu: np.ndarray | None = None  # row multipliers at it
    under: Under | None = None
    floored: bool = False  # the bound is J's own floor, 0 (exact without recomputation)
    lifted: LiftedNode | None = None  # the lifted relaxation's answer on the box
    reduced: tuple | None = None  # the box tightened by the lifted bound's reduced costs (children split it)
    tightened: bool = False  # its box went through optimization-based bound tightening

    def __lt__(self, other):
        return self.bound < other.bound

    def split_box(self) -> tuple:
        """The box its children split: the reduced-cost box when there is one, else its own."""
        return self.reduced if self.reduced is not None else (self.lower, self.upper)


def _bound_at(q: Quartic, u: Under, lower, upper, z, nu) -> float:
    g, grad, _ = under_value(q, u, z)
    return _dual_bound(q, lower, upper, z, g, grad, nu)


def _dual_bound(q: Quartic, lower, upper, z, g, grad, nu) -> float:
    """The weak-duality bound of the module docstring from the underestimator's value g and
    gradient at z and the row multipliers ν."""
    qv = grad + q.D.T @ nu
    box = np.minimum(qv * lower, qv * upper).sum()
    return float(g - grad @ z - nu @ q.d0 - np.abs(nu) @ q.rate + box)


def _minimize_under(q: Quartic, u: Under, lower, upper, z, steps: int):
    """A few Newton steps (each a QP with the box and the rate rows, by DAQP, with a backtracking
    line search) on the convex underestimator: ``(z, ν)``."""
    import daqp

    n = q.n
    nu = np.zeros(n)
    A = np.ascontiguousarray(q.D)
    sense = np.zeros(2 * n, dtype=np.int32)
    for _ in range(steps):
        g0, grad, hess = under_value(q, u, z)
        hess = hess + 1e-12 * max(1.0, np.abs(hess).max()) * np.eye(n)
        Dz = q.D @ z
        upper_d = np.concatenate([upper - z, q.rate + q.d0 - Dz])
        lower_d = np.concatenate([lower - z, -q.rate + q.d0 - Dz])
        d, _, flag, info = daqp.solve(np.ascontiguousarray(hess), grad, A, upper_d, lower_d, sense.copy(),
                                      primal_tol=1e-12, dual_tol=1e-12)
        if int(flag) < 0:
            break
        lam = np.asarray(info["lam"])
        decrement = -float(grad @ d)
        if decrement <= 1e-14 * max(1.0, abs(g0)):
            nu = lam[n:]
            break
        t = 1.0
        while t > 1e-8:
            trial = np.clip(z + t * d, lower, upper)
            if under_value(q, u, trial, False)[0] <= g0 - 1e-4 * t * decrement:
                break
            t /= 2
        else:
            break
        z = trial
        nu = lam[n:]
        if decrement <= 1e-12 * max(1.0, abs(g0)):
            break
    return z, nu


def evaluate_node(q: Quartic, node: Node, start, steps: int, cutoff: float = math.inf,
                  relaxation: LiftedRelaxation | None = None) -> Node:
    """The node's bound (module docstring), its minimizer and multipliers; ``bound = inf`` when
    the box holds no feasible point with ``J <= cutoff``. With a ``relaxation``, the bound is the
    larger of the per-residual one and the lifted relaxation's, and ``node.reduced`` the box its
    reduced costs leave under the cutoff."""
    tight = q.tighten(node.lower, node.upper, cutoff)
    if tight is None:
        node.bound = math.inf
        return node
    node.lower, node.upper = tight
    u = underestimator(q, node.lower, node.upper)
    z = np.clip(start, node.lower, node.upper)
    z, nu = _minimize_under(q, u, node.lower, node.upper, z, steps)
    node.point, node.under = z, u
    g, grad, _ = under_value(q, u, z)
    with_rows = _dual_bound(q, node.lower, node.upper, z, g, grad, nu)
    without = _dual_bound(q, node.lower, node.upper, z, g, grad, np.zeros_like(nu))
    node.nu = nu if with_rows >= without else np.zeros_like(nu)
    node.bound = max(0.0, with_rows, without)  # J >= 0: a sum of squares with nonnegative weights
    node.floored = node.bound == 0.0
    if relaxation is not None:
        lifted = relaxation.solve(node.lower, node.upper)
        if lifted is not None and lifted.bound > node.bound:
            node.lifted, node.bound, node.floored = lifted, lifted.bound, False
            if math.isfinite(cutoff) and lifted.bound <= cutoff:
                node.reduced = reduced_cost_box(lifted, cutoff)
    return node


def branch_variable(q: Quartic, node: Node) -> int:
    """The input whose interval contributes most to the underestimation (the widest reach when
    none does)."""
    width = node.upper - node.lower
    share = q.absM.sum(axis=1) * width  # (T, n): each input's part of a residual's reach
    share = share / np.maximum(share.sum(axis=1, keepdims=True), 1e-300)
    score = node.under.error @ share
    if not np.any(score > 0):
        score = share.sum(axis=0) * width
    return int(np.argmax(score))


# ---------------------------------------------------------------------------- exact bounds
def exact_bound(q: Quartic, node: Node) -> Rational:
    """The node's bound recomputed in rational arithmetic from its ``ẑ, ν`` and its choice of
    terms (the intervals, αBB weights, residuals, gradient and the box minimum all exact)."""
    F = Rational
    n = q.n
    u = node.under
    lower = [F(v) for v in node.lower]
    upper = [F(v) for v in node.upper]
    z = [F(v) for v in node.point]
    nu = [F(v) for v in node.nu]
    data = q.rational
    rho, mu = data["rho"], data["mu"]
    grad = [F(0)] * n
    g = F(0)
    for t in range(len(q.w)):
        c, d2, w, M = data["C"][t], data["d2"][t], data["w"][t], data["M"][t]
        x = [c[i] + sum(m * z[j] for j, m in M[i].items()) for i in range(2)]
        s = x[0] ** 2 + x[1] ** 2 - d2
        if u.convex or (not u.secant[t] and u.a[t] == 0.0):
            g += w * s * s
            coef = [4 * w * s * x[i] for i in range(2)]
        else:
            lo = [c[i] + sum(m * (lower[j] if m > 0 else upper[j]) for j, m in M[i].items()) for i in range(2)]
            hi = [c[i] + sum(m * (upper[j] if m > 0 else lower[j]) for j, m in M[i].items()) for i in range(2)]
            if u.secant[t]:
                sigma = sum((lo[i] + hi[i]) * x[i] - lo[i] * hi[i] for i in range(2))
                over, short = max(s, F(0)), max(d2 - sigma, F(0))
                g += w * (over * over + short * short)
                coef = [4 * w * over * x[i] - 2 * w * short * (lo[i] + hi[i]) for i in range(2)]
            else:
                near = [lo[i] if lo[i] > 0 else (-hi[i] if hi[i] < 0 else F(0)) for i in range(2)]
                a = 2 * w * max(F(0), d2 - near[0] ** 2 - near[1] ** 2)
                g += w * s * s + a * sum((x[i] - lo[i]) * (x[i] - hi[i]) for i in range(2))
                coef = [4 * w * s * x[i] + a * (2 * x[i] - lo[i] - hi[i]) for i in range(2)]
        for i in range(2):
            for j, m in M[i].items():
                grad[j] += coef[i] * m
    D, d0 = data["D"], data["d0"]
    inc = [sum(m * z[j] for j, m in D[r].items()) - d0[r] for r in range(n)]
    g += rho * sum(v * v for v in inc) + mu * sum(v * v for v in z)
    qv = list(grad)
    for r in range(n):
        for j, m in D[r].items():
            grad[j] += 2 * rho * m * inc[r]
            qv[j] += 2 * rho * m * inc[r] + m * nu[r]
    for j in range(n):
        grad[j] += 2 * mu * z[j]
        qv[j] += 2 * mu * z[j]
    value = g - sum(grad[j] * z[j] for j in range(n)) - sum(nu[r] * d0[r] for r in range(n)) \
        - sum(abs(nu[r]) * data["rate"][r] for r in range(n))
    return exactly(value + sum(min(qv[j] * lower[j], qv[j] * upper[j]) for j in range(n)))


# ---------------------------------------------------------------------------- the search
@dataclass
class Search:
    """The outcome of :func:`branch_and_bound`."""

    status: str
    incumbent: np.ndarray
    objective: float
    lower_bound: float
    nodes: int
    closed_convex: int  # leaves closed by the local certificate (J convex on the box)
    heuristic_calls: int
    exact: bool
    elapsed: float
    trace: list  # (nodes, seconds, lower bound, J)


def _heuristic(problem, method: str, start: np.ndarray):
    from . import solve

    result = solve(problem, method=method, initial_guess=start.reshape(problem.input_shape))
    if result.status not in ("optimal", "max_iterations") or not np.all(np.isfinite(result.inputs)):
        return None
    return problem.repair(result.inputs.ravel())


def branch_and_bound(problem, settings: BranchBoundSettings = BranchBoundSettings(), incumbent=None,
                     deadline: float = math.inf) -> Search:
    """Best-first spatial branch and bound (module docstring) from an optional incumbent (inputs)."""
    started = time.perf_counter()
    stop_at = min(deadline, started + settings.time_limit)
    q = Quartic(problem)
    candidates = [np.clip(problem.default_guess().ravel(), q.lower, q.upper)]
    if incumbent is not None:
        given = problem.repair(np.asarray(incumbent, float).ravel())
        if not np.allclose(given, candidates[0], rtol=0, atol=1e-12):
            candidates.append(given)
    best_z, best_J = None, math.inf
    calls = 0

    def improve(start, method):
        """The start and the heuristic's answer from it, kept when feasible and better."""
        nonlocal best_z, best_J, calls
        calls += 1
        for point in (start, _heuristic(problem, method, start)):
            if point is not None and problem.constraint_violation(point) <= 1e-9:
                J = q.objective(point)
                if J < best_J:
                    best_z, best_J = point, J

    def tolerance():
        return max(settings.abs_gap, settings.gap * abs(best_J))

    def closed(bound):
        return best_J - bound <= tolerance()

    for z in candidates:
        improve(z, settings.root_heuristic)

    relaxation = LiftedRelaxation(q) if settings.lifted else None
    root = evaluate_node(q, Node(q.lower.copy(), q.upper.copy()), best_z, settings.newton_steps, best_J, relaxation)
    heap, leaves, nodes, convex = [root], [], 1, 0
    trace = [(1, time.perf_counter() - started, root.bound, best_J)]
    status = "optimal"
    while heap:
        node = heap[0]
        if closed(node.bound):
            break  # every open node is within the gap (best-first)
        if time.perf_counter() >= stop_at:
            status = "time_limit"
            break
        if nodes >= settings.max_nodes:
            status = "max_iterations"
            break
        heapq.heappop(heap)
        if relaxation is not None and settings.obbt_rounds and not node.tightened and _worth_tightening(
                relaxation.round_time, relaxation.mean_solve_time, stop_at - time.perf_counter(),
                relative_gap(best_J, node.bound)):
            node = _tightened(q, relaxation, node, best_J, settings, stop_at, closed)
            nodes += 1
            if node is None:
                continue
            if closed(node.bound):
                leaves.append(node)
            else:
                heapq.heappush(heap, node)
            continue
        j = branch_variable(q, node)
        box_lower, box_upper = node.split_box()
        cut = node.point[j]
        width = box_upper[j] - box_lower[j]
        if not (box_lower[j] + 0.2 * width < cut < box_upper[j] - 0.2 * width):
            cut = box_lower[j] + width / 2
        for side in (0, 1):
            lower, upper = box_lower.copy(), box_upper.copy()
            (upper if side == 0 else lower)[j] = cut
            child = evaluate_node(q, Node(lower, upper), node.point, settings.newton_steps,
                                  best_J, relaxation)
            nodes += 1
            if child.bound == math.inf:
                continue
            if q.objective(child.point) < best_J - tolerance() / 10:
                improve(child.point, settings.heuristic)
            if closed(child.bound):
                leaves.append(child)
                convex += child.under is not None and child.under.convex
            else:
                heapq.heappush(heap, child)
        if nodes % 50 < 2:
            trace.append((nodes, time.perf_counter() - started, heap[0].bound if heap else best_J, best_J))
    open_bound = min((n.bound for n in heap), default=math.inf)
    leaf_bound = min((n.bound for n in leaves), default=math.inf)
    lower_bound = min(open_bound, leaf_bound, best_J)
    exact = False
    if settings.exact and math.isfinite(lower_bound):
        # every node whose bound decides the answer, recomputed in rational arithmetic; the others
        # lie above it by far more than the rounding of their floating-point bounds
        margin = EXACT_MARGIN * max(1.0, abs(lower_bound))
        deciding = [n for n in leaves + heap if n.bound < lower_bound + margin and n.point is not None]
        if any(n.floored for n in deciding):
            exact, lower_bound = True, 0.0  # J >= 0 exactly
        elif deciding:
            exact_lb = None
            for n in deciding:  # within the time limit; beyond it the bound stays floating-point
                if time.perf_counter() >= stop_at + EXACT_GRACE * settings.time_limit:
                    exact_lb = None
                    break
                value = max(Rational(0), relaxation.exact_bound(n.lifted) if n.lifted is not None
                            else exact_bound(q, n))
                exact_lb = value if exact_lb is None else min(exact_lb, value)
            if exact_lb is not None:
                exact = float(exact_lb) <= best_J
                lower_bound = min(float(exact_lb), best_J)
    elapsed = time.perf_counter() - started
    trace.append((nodes, elapsed, lower_bound, best_J))
    if status == "optimal" and not certifies(best_J, lower_bound, settings.gap, settings.abs_gap):
        status = "max_iterations"
    return Search(status, best_z, best_J, lower_bound, nodes, convex, calls, exact, elapsed, trace)


OBBT_WIDE_GAP = 0.05  # a node this far below J (relative) is tightened even when a round is costly
OBBT_CHEAP_NODES = 200  # a round under this many node solves is cheap (estimated before one has run: 2n x 4)


def _worth_tightening(round_time: float, node_time: float, time_left: float, gap: float) -> bool:
    """Whether to tighten a node before splitting it (a round: 2n solves of the relaxation, each
    carrying the cutoff's cone). Never when the round would not finish in the time left; always
    when it is cheap, under a quarter of the time left and under :data:`OBBT_CHEAP_NODES` node
    solves; otherwise only if the node's bound is more than :data:`OBBT_WIDE_GAP` below J. A
    bound within a few percent of J is one that branching closes: the five-robot t = 0 problem,
    2.3 % at the root, is proven in about 240 nodes (10 s), where rounds at 64 solves of about 55
    ms each took 40 s; a wider one is a steady sample's nearly flat J, where branching stalls and
    one round certifies (five-robot k = 100: 20 % at the root, proven after one round in 7-9 s,
    open after 1,300 nodes and 60 s without). The cheap case is set by node solves, not by the
    time limit alone, so that a longer limit does not turn a proof by branching into a costlier
    one by tightening (it did: at N = 5 the 60 s default tightened where 10 s branched)."""
    if round_time >= time_left:
        return False
    if round_time < time_left / 4 and round_time < OBBT_CHEAP_NODES * node_time:
        return True
    return gap > OBBT_WIDE_GAP


def _tightened(q: Quartic, relaxation: LiftedRelaxation, node: Node, cutoff: float, settings, stop_at: float,
               closed):
    """The node re-evaluated on its box after rounds of optimization-based bound tightening
    (:meth:`~relaxmpc.solvers.lifted.LiftedRelaxation.tighten`, then interval propagation) while a
    round shrinks the box's total width by at least a fifth; None when they prove it holds no point
    with ``J <= cutoff``; ``closed(bound)`` says when a bound closes a node."""
    lower, upper = node.split_box()
    limit = cutoff * (1 + 1e-9) + 1e-12
    child = node
    for _ in range(settings.obbt_rounds):
        if relaxation.round_time >= stop_at - time.perf_counter():
            break  # the round would not finish in time
        before = float(np.sum(upper - lower))
        box = relaxation.tighten(lower, upper, limit, stop_at)
        box = None if box is None else q.tighten(*box, cutoff)
        if box is None:
            return None
        lower, upper = box
        child = evaluate_node(q, Node(lower.copy(), upper.copy()), node.point, settings.newton_steps, cutoff,
                              relaxation)
        if child.bound == math.inf:
            return None
        if closed(child.bound) or float(np.sum(upper - lower)) > 0.8 * before:
            break
    child.tightened = True
    return child


# ---------------------------------------------------------------------------- the method
def solve_global(problem, request) -> SolveResult:
    """The ``global`` method: :func:`branch_and_bound` from the request's start."""
    settings: BranchBoundSettings = request.settings
    started = time.perf_counter()
    search = branch_and_bound(problem, settings, incumbent=request.initial_guess, deadline=request.deadline)
    gap = relative_gap(search.objective, search.lower_bound)
    stats = {"lower_bound": search.lower_bound, "gap": gap, "nodes": search.nodes, "exact": search.exact,
             "closed_convex": search.closed_convex, "heuristic_calls": search.heuristic_calls,
             "trace": search.trace}
    if search.incumbent is None:
        return SolveResult("solver_error", math.nan, np.full(problem.input_shape, np.nan), search.nodes,
                           time.perf_counter() - started, solver="branch-and-bound",
                           message="no feasible point found", stats=stats)
    kind = "exact" if search.exact else "floating-point"
    message = (f"proven: J = {search.objective:.10g}, {kind} lower bound {search.lower_bound:.10g} after "
               f"{search.nodes} nodes" if search.status == "optimal" else
               f"not proven ({search.status}): J = {search.objective:.10g}, {kind} lower bound "
               f"{search.lower_bound:.10g} after {search.nodes} nodes")
    return SolveResult(search.status, search.objective, search.incumbent.reshape(problem.input_shape), search.nodes,
                       time.perf_counter() - started, solver="branch-and-bound", message=message, stats=stats)


def certify(problem, gap: float = CERTIFY_GAP, abs_gap: float = CERTIFY_ABS_GAP, time_limit: float = 60.0,
            **options) -> SolveResult:
    """Prove the distance MPC's global optimum with relaxmpc's own branch and bound (the method
    ``global``; the module docstring of :mod:`relaxmpc.solvers.branch_bound`).

    Parameters
    ----------
    problem : MPCProblem
        A distance MPC of single-integrator followers with box input limits (its costs: distance
        tracking, input rate, input magnitude); anything else is refused by name.
    gap, abs_gap : float
        Proven when ``J - LB <= gap |J|`` or ``J - LB <= abs_gap``.
    time_limit : float
        Seconds; ``time_limit`` status with the bound reached when it runs out.
    **options
        Other :class:`BranchBoundSettings` fields, and ``initial_guess`` (an incumbent to start
        from, e.g. the closed loop's plan).

    Returns
    -------
    SolveResult
        ``optimal`` only when the gap is proven; ``stats["lower_bound"]`` (exact when
        ``stats["exact"]``), ``stats["gap"]`` (relative), ``stats["nodes"]``, ``stats["trace"]``
        (nodes, seconds, bound, J).
    """
    from . import solve

    return solve(problem, method="global", gap=gap, abs_gap=abs_gap, time_limit=time_limit, **options)
