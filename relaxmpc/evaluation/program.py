"""A problem compiled for the structured step: its built-in parts as the tables the kernels read
(``relaxmpc.kernels.evaluate``), every other part as a user evaluator in NumPy, and the block
layout their couplings give.

Each part of a problem finds its evaluator here, as cvxpy maps atoms to solver forms:

* cost terms: :class:`~relaxmpc.DistanceTracking`, :class:`~relaxmpc.BearingTracking`,
  :class:`~relaxmpc.AbsoluteTracking` and :class:`~relaxmpc.CentroidTracking` become entries of the
  edge-residual table, :class:`~relaxmpc.InputRate` and :class:`~relaxmpc.InputMagnitude` the input
  quadratics; a term written as pairs of robots (:class:`~relaxmpc.PairTerm`) gives the kernels its
  residuals and their derivatives in the edge vectors; any other least-squares term is assembled
  from its Jacobian, by the same compiled scatter per step, robot and coupled pair where the
  Jacobian is in the positions with one step per residual and otherwise chained through the
  prediction, its curvature by differences where it gives none
  (:mod:`relaxmpc.evaluation.differences`); any smooth term from its gradient and Hessian blocks;
* constraints: :class:`~relaxmpc.InputLimits` (box) become the bounds and rate rows of the step QP
  (the norm set: cones), :class:`~relaxmpc.MinimumDistance` edge rows,
  :class:`~relaxmpc.LinearPositionConstraint` (and :class:`~relaxmpc.BearingCone`) rows linear in
  the positions, :class:`~relaxmpc.LinearInputConstraint` rows in the inputs; any other constraint
  is linearized from its Jacobian;
* models: the single integrator and the unicycle are compiled; any other model is predicted by
  its own step function, its position sensitivities formed per follower in NumPy.

A built-in part whose class a user subclasses and whose evaluation methods the subclass overrides
is evaluated as a user part (through its own methods), never by the kernel of its parent.
The paper's problem is not a special case: it is the sum of its terms.
"""

from __future__ import annotations

import contextlib

import numpy as np
import scipy.sparse as sp

from ..kernels import evaluate as K
from ..modelling import constraints as C
from ..modelling import models as M
from ..modelling import terms as T
from ..modelling.models import Trajectory, applied_index
from . import differences as D
from .layout import block_layout

_COST_METHODS = ("residuals", "jacobian", "value", "gradient", "curvature")
_CON_METHODS = ("values", "jacobian", "rows", "_pairs")
DENSE_USER_MODEL = 256  # a user least-squares term's model is formed densely up to this many inputs
_LINEAR_METHODS = ("values", "jacobian")  # a linear constraint's data is its rows(), which subclasses may build


def _builtin(obj, classes: tuple, methods: tuple) -> type | None:
    """The built-in class among ``classes`` whose evaluation ``obj`` inherits unchanged, or None."""
    cls = type(obj)
    for base in classes:
        if isinstance(obj, base):
            if all(getattr(cls, name, None) is getattr(base, name, None) for name in methods):
                return base
            return None
    return None


class LayoutChanged(Exception):
    """A user part coupled two followers that its first evaluation did not (the layout grows)."""

    def __init__(self, pairs):
        super().__init__("new coupled follower pairs")
        self.pairs = pairs


class Program:
    """The compiled description of one problem (see the module docstring)."""

    def __init__(self, problem, extra_pairs: tuple = ()):
        p = problem
        self.problem = p
        N, F, nu = p.n_robots, p.n_followers, p.n_inputs
        Np, Nc, Te = p.prediction_horizon, p.control_horizon, p.sample_time
        self.N, self.F, self.nu, self.Np, self.Nc, self.n = N, F, nu, Np, Nc, p.n_vars
        model = p.model
        if type(model) is M.SingleIntegrator:
            kind = K.SINGLE_INTEGRATOR
        elif type(model) is M.Unicycle:
            kind = K.UNICYCLE
        else:
            kind = K.GIVEN
        self.model_kind = kind
        states = p.initial_states
        p0 = np.ascontiguousarray(states[:, :2], dtype=float)
        theta0 = np.ascontiguousarray(states[:, 2], dtype=float) if kind == K.UNICYCLE else np.zeros(F)
        drift = np.zeros((F, 2)) if p.drift is None else np.ascontiguousarray(p.drift[1:], dtype=float)
        previous = np.ascontiguousarray(p.previous_inputs[1:].reshape(-1), dtype=float)
        hold = np.ascontiguousarray(p.hold, dtype=float)
        applied = applied_index(Np, Nc).astype(np.int64)
        leader = np.ascontiguousarray(p.leader_positions, dtype=float)
        self.model = (kind, float(Te), hold, applied, p0, theta0, leader, drift, previous, nu)
        # ---------------------------------------------------------------- costs
        entries = []  # (kind, a, b, weight, p0, p1)
        w_rate = w_mag = 0.0
        self.user_costs = []
        self.l1_parts = []  # l1 terms: slack rows in the step QP (L1Part)
        for term in p.costs:
            base = _builtin(term, (T.DistanceTracking, T.BearingTracking, T.AbsoluteTracking, T.CentroidTracking,
                                   T.InputRate, T.InputMagnitude), _COST_METHODS)
            if base is T.DistanceTracking:
                entries += [(K.DISTANCE, a, b, term.weight, t, 0.0) for (a, b), t in
                            zip(term.edges, term.squared_targets)]
            elif base is T.BearingTracking:
                entries += [(K.BEARING, a, b, term.weight, v[0], v[1]) for (a, b), v in
                            zip(term.edges, term.bearings)]
            elif base is T.AbsoluteTracking:
                entries += [(K.OFFSET, 0, f + 1, term.weight, o[0], o[1]) for f, o in enumerate(term.offsets)]
            elif base is T.CentroidTracking:
                P = term.desired_positions
                w = term.weight / N
                entries += [(K.OFFSET, i, j, w, *(P[j] - P[i])) for i in range(N) for j in range(i + 1, N)]
            elif base is T.InputRate:
                w_rate += term.weight
            elif base is T.InputMagnitude:
                w_mag += term.weight
            elif isinstance(term, T.PairTerm) and _builtin(term, (T.PairTerm,), _COST_METHODS) is T.PairTerm:
                self.user_costs.append(PairPart(self, term))
            elif isinstance(term, T.L1Cost):
                self.l1_parts.append(L1Part(self, term))
            elif isinstance(term, T.LeastSquaresCost):
                self.user_costs.append(LeastSquaresPart(self, term))
            else:
                self.user_costs.append(SmoothPart(self, term))
        e = np.array(entries, dtype=float).reshape(-1, 6)
        ekind = e[:, 0].astype(np.int64)
        ea, eb = e[:, 1].astype(np.int64), e[:, 2].astype(np.int64)
        self._entries = (ekind, ea, eb, np.ascontiguousarray(e[:, 3]), np.ascontiguousarray(e[:, 4:6]))
        self.rate_weight, self.magnitude_weight = float(w_rate), float(w_mag)
        # ---------------------------------------------------------------- constraints
        self.limits = p.input_limits
        n = self.n
        if self.limits is None:
            lb, ub, rate = np.full(n, -np.inf), np.full(n, np.inf), np.full(n, np.inf)
        elif self.limits.set == "box":
            lb, ub, rate = (np.ascontiguousarray(a, dtype=float) for a in self.limits.tiled(p))
        else:  # the norm set: cones in the step QP; no bounds or rate rows
            lb, ub, rate = np.full(n, -np.inf), np.full(n, np.inf), np.full(n, np.inf)
        self.lim = (lb, ub, rate)
        self.cones = self.limits is not None and self.limits.set == "norm"
        self.rate_rows = self.limits is not None and self.limits.set == "box"
        edge_rows, pos_rows, in_rows = [], [], []
        self.user_rows = []
        self.row_names = []  # one name per compiled row block, for messages
        for con in p.constraints:
            if isinstance(con, C.InputLimits):
                continue
            base = _builtin(con, (C.MinimumDistance,), _CON_METHODS) or \
                _builtin(con, (C.LinearPositionConstraint, C.LinearInputConstraint), _LINEAR_METHODS)
            if base is C.MinimumDistance:
                t = con.distance ** 2
                edge_rows += [(a, b, k, t) for k in range(Np) for (a, b) in con._pairs(N)]
            elif base is C.LinearPositionConstraint:
                pos_rows.append(_one_sided(*con.rows(p)))
            elif base is C.LinearInputConstraint:
                in_rows.append(_one_sided(*con.rows(p)))
            else:
                self.user_rows.append(RowsPart(self, con))
        r = np.array(edge_rows, dtype=float).reshape(-1, 4)
        self.rows = (np.zeros(len(r), np.int64), r[:, 0].astype(np.int64), r[:, 1].astype(np.int64),
                     r[:, 2].astype(np.int64), np.ascontiguousarray(np.column_stack([r[:, 3], np.zeros(len(r))])))
        self.prows = _stack_rows(pos_rows, Np * N * 2)
        self.irows = _stack_rows(in_rows, n)
        self.n_compiled_rows = len(r) + self.prows[3].size + self.irows[3].size
        # nonzeros of the linearized rows: an edge row 2 b (both ends' blocks), a position row b
        # per position entry, an input row its own
        b = nu * Nc
        per_prow = np.diff(self.prows[0]) * b
        per_irow = np.diff(self.irows[0])
        self.row_width = int(max(2 * b, int(per_prow.max()) if per_prow.size else 0,
                                 int(per_irow.max()) if per_irow.size else 0))
        self.row_nnz = int(len(r) * 2 * b + per_prow.sum() + per_irow.sum())
        self.has_rows = self.n_compiled_rows > 0 or bool(self.user_rows) or bool(self.l1_parts)
        # ---------------------------------------------------------------- layout
        pairs = {(min(a, b) - 1, max(a, b) - 1) for a, b in zip(ea.tolist(), eb.tolist()) if a > 0 and b > 0}
        for part in self.user_costs:
            pairs |= part.pairs()
        pairs |= set(extra_pairs)
        self.layout = block_layout(F, nu, Nc, tuple(sorted(pairs)))
        lay = self.layout
        slot = np.array([lay.pair_slot(a - 1, b - 1) if a > 0 and b > 0 else -1 for a, b in
                         zip(ea.tolist(), eb.tolist())], dtype=np.int64)
        self.costs = (*self._entries, slot, self.rate_weight, self.magnitude_weight)
        self.lay = (lay.zindex, lay.block_of, lay.local_of, lay.position, lay.colptr, lay.rows, lay.slot,
                    lay.structural)
        self._freeze()
        self.compiled = not self.user_costs and not self.user_rows and not self.l1_parts and kind != K.GIVEN
        self._scratch = None
        self.b = nu * Nc
        self.S_shape = (Np, F, 2, self.b) if kind != K.SINGLE_INTEGRATOR else (1, 1, 2, 1)

    def _freeze(self) -> None:
        """Every array the kernels read made read-only: one compiled specialization whatever the
        flags of the problem's own arrays. Each mix of flags is a new signature of every kernel,
        about a minute to compile: a problem whose arrays were read-only and its copy through
        pickle (writable again), as a pool or Dask worker receives it, compiled twice."""
        self.model, self.costs, self.lim, self.rows, self.prows, self.irows, self.lay = (
            _read_only(t) for t in (self.model, self.costs, self.lim, self.rows, self.prows, self.irows, self.lay))
        self.previous = self.model[8]  # the previous inputs, as the kernels read them

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._freeze()  # unpickled arrays are writable

    # ---------------------------------------------------------------- evaluation
    def new_positions(self) -> np.ndarray:
        """A positions buffer (Np, N, 2)."""
        return np.empty((self.Np, self.N, 2))

    def new_sensitivities(self) -> np.ndarray:
        """A sensitivities buffer (the single integrator's is a placeholder)."""
        return np.zeros(self.S_shape)

    def point(self, z: np.ndarray, penalty: float = 0.0, sensitivities: bool = True) -> Point:
        """The problem's values (and what the model needs) at z."""
        return Point(self, z, penalty, sensitivities)

    def model_at(self, z: np.ndarray, curvature: str = "newton", alpha: float = 1.0):
        """``(g, H)`` of the SCP model at z as it is assembled, before any definiteness
        treatment: ``curvature`` ``"gauss-newton"``, ``"convexified"`` or ``"newton"`` (its negative
        curvature scaled by ``alpha``); H a :class:`~relaxmpc.qp.BlockMatrix`."""
        from ..qp.form import BlockMatrix

        code = {"gauss-newton": K.GAUSS_NEWTON, "convexified": K.CONVEXIFIED, "newton": K.NEWTON}[curvature]
        point = self.point(np.ascontiguousarray(z, dtype=float).reshape(-1))
        H = BlockMatrix.zeros(self.layout)
        g = np.zeros(self.n)
        K.model_blocks(point.z, point.P, point.S, self.model, self.costs, self.lay, code, float(alpha), H.diag,
                       H.off, g)
        point.user_model(H, g, code)
        return g, H

    def compiled_values(self, z: np.ndarray) -> tuple[float, float]:
        """``(J, largest constraint-row violation)`` at z for a program whose parts are all
        compiled (the compiled loop's start and end; no :class:`Point`)."""
        if self._scratch is None:
            self._scratch = (self.new_positions(), np.zeros((1, 1, 2, 1)))
        P, S = self._scratch
        K.predict(z, self.model, P, S, False)
        J = K.cost_value(z, P, self.model, self.costs)
        worst = K.row_violation(z, P, self.model, self.rows, self.prows, self.irows)[1] if self.n_compiled_rows \
            else 0.0
        return float(J), float(worst)

    def objective(self, z: np.ndarray) -> float:
        """J at z through the structured evaluation."""
        return self.point(np.ascontiguousarray(z, dtype=float).reshape(-1), sensitivities=False).J

    def limits_violation(self, z: np.ndarray) -> float:
        """Largest violation of the input limits (box or norm) at z."""
        if self.limits is None:
            return 0.0
        if self.limits.set == "box":
            lb, ub, rate = self.lim
            return float(K.limits_violation(z, self.previous, lb, ub, rate))
        return float(self.limits.violation(self.problem, z))


def _one_sided(A, lower, upper):
    """``lower <= A x <= upper`` as ``[A; -A] x <= [upper; -lower]`` (finite bounds only)."""
    A = sp.csr_matrix(A)
    up, lo = np.isfinite(upper), np.isfinite(lower)
    rows = sp.vstack([A[np.flatnonzero(up)], -A[np.flatnonzero(lo)]], format="csr")
    return rows, np.concatenate([np.asarray(upper, float)[up], -np.asarray(lower, float)[lo]])


def _read_only(arrays: tuple) -> tuple:
    """The tuple with each array a read-only view of itself (other entries as they are)."""
    out = []
    for a in arrays:
        if isinstance(a, np.ndarray) and a.flags.writeable:
            a = a.view()
            a.flags.writeable = False
        out.append(a)
    return tuple(out)


def _stack_rows(parts: list, width: int) -> tuple:
    if not parts:
        return (np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0))
    A = sp.vstack([a for a, _ in parts], format="csr")
    A.sum_duplicates()
    A.sort_indices()
    upper = np.concatenate([u for _, u in parts])
    return (A.indptr.astype(np.int64), A.indices.astype(np.int64), np.ascontiguousarray(A.data, dtype=float),
            np.ascontiguousarray(upper, dtype=float))


# ---------------------------------------------------------------------------- points
class Point:
    """The values of a problem at one input sequence z: J, the constraint violation (merit with
    the penalty ``penalty``), and on demand the SCP model and the linearized rows."""

    def __init__(self, program: Program, z: np.ndarray, penalty: float, sensitivities: bool):
        self.program, self.z, self.penalty = program, z, penalty
        self.cache: dict = {}  # user parts' values kept for the model at the same point
        prog = program
        self.P = prog.new_positions()
        self.S = prog.new_sensitivities()
        self._trajectory = None
        self.cost_weights = np.zeros(0)  # of the last rows(): the weights of its last (l1 cost) rows
        if prog.model_kind == K.GIVEN:
            t = self.trajectory
            self.P[:] = t.positions
            if sensitivities:
                self.S[:] = _given_sensitivities(prog, t)
        else:
            K.predict(z, prog.model, self.P, self.S, sensitivities and prog.model_kind != K.SINGLE_INTEGRATOR)
        self.has_S = sensitivities or prog.model_kind == K.SINGLE_INTEGRATOR
        J = K.cost_value(z, self.P, prog.model, prog.costs)
        for part in prog.user_costs:
            J += part.value(self)
        self.l1_residuals = [part.residuals(self) for part in prog.l1_parts]
        for part, r in zip(prog.l1_parts, self.l1_residuals):
            J += part.term.weight * float(np.sum(np.abs(r)))
        self.J = float(J)
        total, worst = 0.0, 0.0
        if prog.n_compiled_rows:
            total, worst = K.row_violation(z, self.P, prog.model, prog.rows, prog.prows, prog.irows)
        self.user_row_values = []
        for part in prog.user_rows:
            v = part.values(self)
            self.user_row_values.append(v)
            if v.size:
                total += float(np.sum(np.maximum(v, 0.0)))
                worst = max(worst, float(np.max(v)))
        self.violation_sum, self.violation = float(total), float(worst)
        self.merit = self.J + penalty * self.violation_sum

    @property
    def trajectory(self) -> Trajectory:
        """The :class:`~relaxmpc.Trajectory` user parts read (shared by all of them)."""
        if self._trajectory is None:
            prog, p = self.program, self.program.problem
            if prog.model_kind == K.GIVEN:
                self._trajectory = p.predict(self.z)
            else:
                U = self.z.reshape(p.input_shape)
                inc = (p.increment_matrix @ self.z - p.increment_offset).reshape(p.input_shape)
                if prog.model_kind == K.SINGLE_INTEGRATOR:
                    states = self.P[:, 1:, :]
                else:
                    th = np.empty((prog.Np, prog.F))
                    K.headings(self.z, prog.model, th)
                    states = np.concatenate([self.P[:, 1:, :], th[:, :, None]], axis=2)
                self._trajectory = Trajectory(U, inc, states, self.P, p)
        return self._trajectory

    # ---------------------------------------------------------------- the model
    def user_model(self, H, g, curvature: int = K.GAUSS_NEWTON) -> None:
        """Add the user cost parts' model to H and g: Gauss-Newton in their residuals (plus the
        positive semidefinite part of their residual curvature unless ``curvature`` is
        Gauss-Newton), or their Hessian blocks."""
        for part in self.program.user_costs:
            part.add_model(self, H, g, curvature)

    def rows(self, lo: np.ndarray, hi: np.ndarray, screen: float):
        """The constraint rows linearized at z, ``values + C δ <= 0``, leaving out those that cannot
        come within ``screen`` of active over ``lo <= δ <= hi``: ``(C (CSR), values, origin)``.

        The l1 terms' rows come last: ``±(r + J_z δ) <= 0`` for each residual, their weights w in
        :attr:`cost_weights` (a step QP gives their slacks the cost w, so together ``w |r + J_z δ|``)."""
        prog = self.program
        n = prog.n
        blocks_C, vals, origins = [], [], []
        if prog.n_compiled_rows:
            cap = prog.n_compiled_rows
            indptr = np.zeros(cap + 1, np.int64)
            indices = np.empty(max(1, prog.row_nnz), np.int64)
            data = np.empty(max(1, prog.row_nnz))
            values = np.empty(max(1, cap))
            origin = np.empty(max(1, cap), np.int64)
            count = K.linearize_rows(self.z, self.P, self.S, prog.model, prog.rows, prog.prows, prog.irows, lo, hi,
                                     screen, indptr, indices, data, values, origin, prog.row_width,
                                     np.zeros(0, np.bool_))
            nnz = indptr[count]
            blocks_C.append(sp.csr_matrix((data[:nnz].copy(), indices[:nnz].copy(), indptr[:count + 1].copy()),
                                          shape=(count, n)))
            vals.append(values[:count].copy())
            origins.append(origin[:count].copy())
        base = prog.n_compiled_rows
        for part, v in zip(prog.user_rows, self.user_row_values):
            Cz = part.jacobian(self)
            keep = _unscreened(v, Cz, lo, hi, screen)
            blocks_C.append(Cz[keep])
            vals.append(v[keep])
            origins.append(base + np.flatnonzero(keep))
            base += v.size
        weights = []
        for part, r in zip(prog.l1_parts, self.l1_residuals):
            Jr = part.jacobian(self)
            C2 = sp.vstack([Jr, -Jr], format="csr")
            v2 = np.concatenate([r, -r])
            keep = _unscreened(v2, C2, lo, hi, screen)
            blocks_C.append(C2[keep])
            vals.append(v2[keep])
            weights.append(np.full(int(np.count_nonzero(keep)), part.term.weight))
            origins.append(base + np.flatnonzero(keep))
            base += v2.size
        self.cost_weights = np.concatenate(weights) if weights else np.zeros(0)
        if not blocks_C:
            return sp.csr_matrix((0, n)), np.zeros(0), np.zeros(0, np.int64)
        Cm = sp.vstack(blocks_C, format="csr")
        return Cm, np.concatenate(vals), np.concatenate(origins)


def _unscreened(values, C, lo, hi, screen) -> np.ndarray:
    if screen < 0 or not values.size:
        return np.ones(values.size, dtype=bool)
    pos, neg = C.maximum(0), C.minimum(0)
    lo_f = np.where(np.isfinite(lo), lo, -1e300)
    hi_f = np.where(np.isfinite(hi), hi, 1e300)
    top = values + pos @ hi_f + neg @ lo_f
    return top >= -screen


def _given_sensitivities(prog: Program, trajectory) -> np.ndarray:
    """``∂p_f(k)/∂(block of f)`` ``(Np, F, 2, b)`` of a user model, by forward sensitivities
    ``S(k+1) = A_k S(k) + B_k E_k`` (followers are independent)."""
    p = prog.problem
    model = p.model
    Np, F, nu, Nc = prog.Np, prog.F, prog.nu, prog.Nc
    nx = model.state_dim
    b = nu * Nc
    U = trajectory.inputs
    applied = applied_index(Np, Nc)
    S = np.zeros((F, nx, b))
    out = np.empty((Np, F, 2, b))
    previous = p.initial_states
    for k in range(Np):
        A, B = model.jacobians(previous, U[applied[k]], p.sample_time)
        S = np.einsum("fab,fbc->fac", np.asarray(A, float), S)
        j = applied[k]
        S[:, :, j * nu:(j + 1) * nu] += np.asarray(B, float)
        out[k] = S[:, :2, :]
        previous = trajectory.states[k]
    return out


# ---------------------------------------------------------------------------- user parts
def _block_scatter(layout, rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, H) -> None:
    """Add the entries (rows, cols, vals) of a symmetric matrix (z order, both triangles given)
    to block storage; raise :class:`LayoutChanged` for entries between uncoupled followers."""
    kr, kc = layout.block_of[rows], layout.block_of[cols]
    lr, lc = layout.local_of[rows], layout.local_of[cols]
    same = kr == kc
    if np.any(same):
        np.add.at(H.diag, (kr[same], lr[same], lc[same]), vals[same])
    lower = kr > kc  # block (i, k) holds rows of the later-eliminated follower i
    if np.any(lower):
        s = layout.slot[kr[lower], kc[lower]]
        bad = s < 0
        if np.any(bad) or not np.all(layout.structural[s[~bad]]):
            order = layout.order
            fr, fc = order[kr[lower]], order[kc[lower]]
            raise LayoutChanged({(int(min(a, b)), int(max(a, b))) for a, b in zip(fr, fc)})
        np.add.at(H.off, (s, lr[lower], lc[lower]), vals[lower])


def _follower_pairs(layout, Jz: sp.csr_matrix) -> set:
    """The follower pairs a Jacobian's rows couple (both in one row)."""
    Jz = sp.csr_matrix(Jz)
    out = set()
    F = layout.n_followers
    if not Jz.nnz or F < 2:
        return out
    follower = (np.asarray(Jz.indices) % layout.width) // layout.nu
    marks = sp.csr_matrix((np.ones(Jz.nnz), follower, Jz.indptr), shape=(Jz.shape[0], F))
    marks.data[:] = 1.0
    co = (marks.T @ marks).tocoo()
    for a, b in zip(co.row.tolist(), co.col.tolist()):
        if a < b:
            out.add((a, b))
    return out


_PAIRS_SEEN: dict = {}  # (term structure, problem shape) -> the follower pairs a user term couples


def _pairs_key(term, problem) -> tuple:
    """What fixes which followers a least-squares term that declares ``fixed_sparsity`` couples:
    its structure key and the problem's shape and model (a later evaluation that couples more
    still grows the layout)."""
    return (type(term), term.structure_key(), problem.n_followers, problem.n_inputs, problem.control_horizon,
            problem.prediction_horizon, problem.model.structure_key())


class LeastSquaresPart:
    """A user least-squares term, assembled sparsely: ``J_z = ∂r/∂z`` chained through the
    prediction, its Gauss-Newton model ``2w J_zᵀJ_z`` scattered into the blocks."""

    def __init__(self, program: Program, term):
        self.program, self.term = program, term
        self._pairs = None
        self._model = None  # an affine input term's constant (J_zᵀ, Gauss-Newton block)
        self._blocks = None  # the curvature's blocks (differences), False when too large
        self._pair_table = None  # the coupled follower pairs as arrays for the position kernels

    def pairs(self) -> set:
        """The follower pairs the term couples, from its Jacobian at the default start and at a
        perturbed point (a later evaluation that couples more grows the layout)."""
        if self._pairs is None:
            p = self.program.problem
            if p.n_followers < 2:  # one follower: nothing to couple
                self._pairs = set()
                return self._pairs
            key = _pairs_key(self.term, p) if getattr(self.term, "fixed_sparsity", False) else None
            # a term with fixed_sparsity: its structure key fixes its pattern (CostTerm.structure_key)
            if key is not None and key in _PAIRS_SEEN:
                self._pairs = set(_PAIRS_SEEN[key])
                return self._pairs
            out = set()
            rng = np.random.default_rng(0)
            from .layout import block_layout as _bl

            lay = _bl(p.n_followers, p.n_inputs, p.control_horizon, ())
            z0 = p.default_guess().reshape(-1)
            for z in (z0, z0 + 0.01 * rng.standard_normal(p.n_vars)):
                t = p.predict(z)
                jac = self.term.jacobian(t)
                out |= _follower_pairs(lay, p.chain(t, jac))
                out |= self._block_pairs(jac)
            self._pairs = out
            if key is not None:
                if len(_PAIRS_SEEN) > 4096:
                    _PAIRS_SEEN.clear()
                _PAIRS_SEEN[key] = frozenset(out)
        return self._pairs

    def _block_pairs(self, jac) -> set:
        """The follower pairs within each block of the curvature by differences: its positive
        semidefinite projection may couple any two followers of a block."""
        J = None if self.term.affine else D.positions_only(jac)
        if J is None:
            return set()
        blocks = D.blocks_of(J, self.program.N)
        self._blocks = False if blocks is None else blocks  # the model's first evaluation reuses them
        if blocks is None:
            return set()
        N = self.program.N
        out = set()
        for members in blocks.members:
            followers = sorted({int(c // 2) % N - 1 for c in members[members >= 0]})
            out |= {(a, b) for i, a in enumerate(followers) for b in followers[i + 1:]}
        return out

    def _residuals(self, point: Point) -> np.ndarray:
        """The term's residuals at the point, computed once per point."""
        key = id(self)
        r = point.cache.get(key)
        if r is None:
            r = point.cache[key] = np.asarray(self.term.residuals(point.trajectory), dtype=float).reshape(-1)
        return r

    def value(self, point: Point) -> float:
        """The part's value at the point: ``weight * ||r||²`` from the residuals the model reuses
        (a term that overrides ``value`` is asked for its own)."""
        if type(self.term).value is not T.LeastSquaresCost.value:
            return float(self.term.value(point.trajectory))
        r = self._residuals(point)
        return float(self.term.weight * (r @ r))

    def _curvature_rows(self, t: Trajectory, r: np.ndarray, jac):
        """``(J, F)``: the term's position Jacobian (None unless it is positions-only) and rows
        whose Gram matrix is its residual curvature by colored differences
        (:mod:`relaxmpc.evaluation.differences`; None where they do not apply)."""
        J = D.positions_only(jac)
        if J is None or self._blocks is False:
            return J, None
        if self._blocks is None or not self._blocks.same_pattern(J):
            self._blocks = D.blocks_of(J, self.program.N)
            if self._blocks is None:  # blocks too large: Gauss-Newton from now on
                self._blocks = False
                return J, None
        return J, D.curvature_rows(self.term, t, r, J, self._blocks)

    def _position_model(self, point: Point, J: sp.csr_matrix, F, r: np.ndarray, H, g) -> bool:
        """Add the model of a term whose Jacobian is in the positions, each residual on one step,
        through per-step position blocks and the compiled scatter of the built-in terms (no
        product with the prediction's sensitivities in NumPy or SciPy); False, with H and g
        untouched, where it does not apply (a residual across steps, a pair outside the
        layout)."""
        prog = self.program
        if self._pair_table is None:
            pairs = sorted(self.pairs())
            pa = np.array([f + 1 for f, _ in pairs], dtype=np.int64)
            pb = np.array([h + 1 for _, h in pairs], dtype=np.int64)
            pair_of = np.full((prog.N, prog.N), -1, dtype=np.int64)
            pair_of[pa, pb] = np.arange(pa.size)
            slots = np.array([prog.layout.pair_slot(f, h) for f, h in pairs], dtype=np.int64)
            self._pair_table = (pa, pb, pair_of, slots)
        pa, pb, pair_of, slots = self._pair_table
        if (slots < 0).any():
            return False
        scale = 2.0 * self.term.weight
        GamD = np.zeros((prog.Np, prog.N, 2, 2))
        GamP = np.zeros((prog.Np, pa.size, 2, 2))
        for A in (J, F):
            if A is not None and not K.position_gram(A.indptr.astype(np.int64), A.indices.astype(np.int64),
                                                     np.asarray(A.data, dtype=float), prog.N, pair_of, scale,
                                                     GamD, GamP):
                return False
        gP = (scale * D.transpose_times(J, r)).reshape(prog.Np, prog.N, 2)
        K.add_position_blocks(point.z, point.P, point.S, prog.model, gP, GamD, pa - 1, pb - 1, slots, GamP,
                              prog.lay, H.diag, H.off, g)
        return True

    def add_model(self, point: Point, H, g, curvature: int = K.GAUSS_NEWTON) -> None:
        """Add the part's model (gradient and Hessian blocks) to H and g: Gauss-Newton, plus
        (unless ``curvature`` is Gauss-Newton) the positive semidefinite part of the residual
        curvature, the term's ``curvature(..., convex_only=True)`` where it gives one, else by
        colored differences of its Jacobian where they apply (rows ``F`` with ``FᵀF`` that
        part). A Jacobian in the positions with one step per residual takes the per-step
        position blocks (:meth:`_position_model`); any other is chained through the prediction
        and its Gram product formed densely (small problems) or sparsely."""
        p, t, w = self.program.problem, point.trajectory, self.term.weight
        r = self._residuals(point)
        m = r.size
        constant = self.term.affine and self.term.needs <= {"inputs"}  # J_z is the same at every point
        Cx = None  # the term's own curvature, in the positions
        if constant and self._model is not None:
            JzT, (rows, cols, data) = self._model
        else:
            jac = self.term.jacobian(t)
            J = F = None
            if curvature != K.GAUSS_NEWTON and not self.term.affine:
                Cx = self.term.curvature(t, r, True)
                if Cx is None:
                    J, F = self._curvature_rows(t, r, jac)
            if not _explicit(Cx):
                J = D.positions_only(jac) if J is None else J
                if J is not None and self._position_model(point, J, F, r, H, g):
                    return
            if F is not None:
                jac = T.TermJacobian(positions=_csr_rows(J, F))
            if p.n_vars <= DENSE_USER_MODEL:
                # small problems: NumPy's dense products beat SciPy's sparse ones (whose per-call
                # overhead was most of an N = 3 step); entries of followers no residual couples
                # are exact zeros, so the nonzeros stay in the block pattern
                with _one_blas_thread(p.n_vars * p.n_vars * r.size):
                    JzT = np.ascontiguousarray(p.chain(t, jac, dense=True).T)
                    GN = 2.0 * w * (JzT @ JzT.T)
                rows, cols = np.nonzero(GN)
                data = GN[rows, cols]
                JzT = JzT[:, :m]
            else:
                Jz = sp.csr_matrix(p.chain(t, jac))
                GN = (2.0 * w * (Jz.T @ Jz)).tocoo()
                JzT = Jz[:m].T.tocsr() if Jz.shape[0] > m else Jz.T.tocsr()
                rows, cols, data = GN.row, GN.col, GN.data
            if constant:
                self._model = (JzT, (rows, cols, data))
        g += 2.0 * w * (JzT @ r)
        _block_scatter(H.layout, rows, cols, data, H)
        if _explicit(Cx):
            Pz = sp.csr_matrix(t.position_jacobian())
            Cz = (2.0 * w * (Pz.T @ sp.csr_matrix(Cx) @ Pz)).tocoo()
            _block_scatter(H.layout, Cz.row, Cz.col, Cz.data, H)


def _explicit(Cx) -> bool:
    """Whether a term's ``curvature()`` gave a (sparse, nonzero) matrix to add."""
    return Cx is not None and sp.issparse(Cx) and Cx.nnz > 0


def _csr_rows(A: sp.csr_matrix, B) -> sp.csr_matrix:
    """``[A; B]`` for CSR matrices (or :class:`~relaxmpc.evaluation.differences.Rows`) of the
    same width, without SciPy's general vstack."""
    return sp.csr_matrix((np.concatenate([A.data, B.data]), np.concatenate([A.indices, B.indices]),
                          np.concatenate([A.indptr, A.indptr[-1] + B.indptr[1:]])),
                         shape=(A.shape[0] + B.shape[0], A.shape[1]))


_BLAS = []  # the threadpoolctl controller, made on first use


def _one_blas_thread(work: int):
    """A context in which BLAS runs on one thread for a product of about ``work`` multiply-adds:
    the dense model's products are a few hundred rows wide, where OpenBLAS's threads cost more
    than they bring, and on a busy machine (a sweep's workers on every core) they wait for each
    other (the model of a transient N = 20 user term: 0.7 ms on one thread, 7.6 ms on two with
    both cores busy). Smaller products than 2^16 run on one thread anyway; setting the limit
    costs about 25 µs."""
    if work < 1 << 16:
        return contextlib.nullcontext()
    if not _BLAS:
        from threadpoolctl import ThreadpoolController

        _BLAS.append(ThreadpoolController())
    return _BLAS[0].limit(limits=1, user_api="blas")


_NO_CURVATURE = np.zeros((0, 0, 2, 2))
FD_STEP = float(np.sqrt(np.finfo(float).eps))  # relative step of a pair term's curvature by differences


class PairPart:
    """A :class:`~relaxmpc.PairTerm`: its NumPy residuals and derivatives in the edge vectors,
    assembled by the compiled edge kernel."""

    def __init__(self, program: Program, term):
        self.program, self.term = program, term
        edges = term.pairs_for(program.problem)
        self.a = np.array([a for a, _ in edges], dtype=np.int64)
        self.b = np.array([b for _, b in edges], dtype=np.int64)
        self.slots = None

    def pairs(self) -> set:
        """The follower pairs the part couples."""
        return {(min(a, b) - 1, max(a, b) - 1) for a, b in zip(self.a.tolist(), self.b.tolist()) if a > 0 and b > 0}

    def _residuals(self, point: Point):
        """``(X, r)`` at the point, computed once per point."""
        key = id(self)
        hit = point.cache.get(key)
        if hit is None:
            X = np.empty((point.P.shape[0], self.a.size, 2))
            K.edge_vectors(point.P, self.a, self.b, X)
            hit = (X, np.asarray(self.term.pair_residuals(X), dtype=float))
            point.cache[key] = hit
        return hit

    def value(self, point: Point) -> float:
        """The term's value at the point."""
        r = self._residuals(point)[1]
        flat = r.reshape(-1)
        return float(self.term.weight * (flat @ flat))

    def _curvature(self, X: np.ndarray, r: np.ndarray, Jx: np.ndarray) -> np.ndarray:
        """``C_x = Σ_q r_q ∇²r_q`` (Np, m, 2, 2) at the pair vectors X (r (Np, m, p) and Jx
        (Np, m, p, 2) the residuals and Jacobian there), from the term's Hessian or by forward
        differences of its Jacobian (column d: ``(Jx(X + h e_d) - Jx(X))ᵀ r / h``); an empty
        array (Gauss-Newton) where that is not finite."""
        Np, m, p = r.shape
        Hr = self.term.pair_hessian(X, p)
        C = np.empty((Np, m, 2, 2))
        if Hr is not None:
            C[:] = np.einsum("kmq,kmqij->kmij", r, Hr)
        else:
            h = FD_STEP * np.maximum(1.0, np.abs(X))
            for d in range(2):
                Xd = X.copy()
                Xd[:, :, d] += h[:, :, d]
                Jd = np.asarray(self.term.pair_jacobian(Xd), dtype=float).reshape(Np, m, p, 2)
                K.difference_curvature(r, Jx, Jd, h, d, C)
        return C if np.isfinite(C).all() else _NO_CURVATURE

    def add_model(self, point: Point, H, g, curvature: int = K.GAUSS_NEWTON) -> None:
        """Add the term's model to H and g through the compiled edge kernel: Gauss-Newton, plus
        the positive semidefinite part of its residual curvature unless ``curvature`` is
        Gauss-Newton."""
        X, r = self._residuals(point)
        if r.ndim == 2:
            r = r[:, :, None]
        Jx = np.asarray(self.term.pair_jacobian(X), dtype=float).reshape(r.shape + (2,))  # (Np, m, p, 2)
        curv = _NO_CURVATURE if curvature == K.GAUSS_NEWTON else self._curvature(X, r, Jx)
        prog = self.program
        if self.slots is None:
            lay = prog.layout
            self.slots = np.array([lay.pair_slot(a - 1, b - 1) if a > 0 and b > 0 else -1
                                   for a, b in zip(self.a.tolist(), self.b.tolist())], dtype=np.int64)
        K.add_pair_residuals(point.z, point.P, point.S, prog.model, self.a, self.b, self.slots,
                             np.ascontiguousarray(r), np.ascontiguousarray(Jx), curv, float(self.term.weight), prog.lay,
                             H.diag, H.off, g)


class SmoothPart:
    """A user smooth term: its gradient parts chained through the prediction, its Hessian blocks
    (when it gives them) chained and scattered into the blocks."""

    def __init__(self, program: Program, term):
        self.program, self.term = program, term
        self._pairs = None

    def pairs(self) -> set:
        """The follower pairs the part couples."""
        if self._pairs is None:
            p = self.program.problem
            t = p.predict(p.default_guess().reshape(-1))
            blocks = self.term.hessian(t)
            out = set()
            if blocks:
                from .layout import block_layout as _bl

                lay = _bl(p.n_followers, p.n_inputs, p.control_horizon, ())
                Hz = _smooth_hessian(p, t, blocks)
                out = _follower_pairs(lay, Hz)
            self._pairs = out
        return self._pairs

    def value(self, point: Point) -> float:
        """The part's value at the point."""
        return float(self.term.value(point.trajectory))

    def add_model(self, point: Point, H, g, curvature: int = K.GAUSS_NEWTON) -> None:
        """Add the part's model (gradient and Hessian blocks) to H and g."""
        p, t = self.program.problem, point.trajectory
        g += p._smooth_gradient(t, self.term)
        blocks = self.term.hessian(t)
        if blocks:
            Hz = _smooth_hessian(p, t, blocks).tocoo()
            _block_scatter(H.layout, Hz.row, Hz.col, Hz.data, H)


def _smooth_hessian(problem, trajectory, blocks) -> sp.csr_matrix:
    maps = {"positions": trajectory.position_jacobian, "states": trajectory.state_jacobian,
            "inputs": lambda: sp.eye(problem.n_vars, format="csr")}
    Hz = sp.csr_matrix((problem.n_vars, problem.n_vars))
    for (a, b), block in blocks.items():
        Ja, Jb = sp.csr_matrix(maps[a]()), sp.csr_matrix(maps[b]())
        Hz = Hz + Ja.T @ sp.csr_matrix(block) @ Jb
    return sp.csr_matrix(0.5 * (Hz + Hz.T))


class RowsPart:
    """A user constraint: its values and its Jacobian chained through the prediction."""

    def __init__(self, program: Program, con):
        self.program, self.con = program, con

    def values(self, point: Point) -> np.ndarray:
        """The constraint values at the point."""
        return np.asarray(self.con.values(point.trajectory), dtype=float).reshape(-1)

    def jacobian(self, point: Point) -> sp.csr_matrix:
        """The values' Jacobian in z (CSR)."""
        return _chained(self.program.problem, point.trajectory, self.con.jacobian)


def _chained(problem, trajectory, jacobian) -> sp.csr_matrix:
    """``jacobian(trajectory)`` chained to d / dz, as CSR without duplicate entries."""
    Jz = problem.chain(trajectory, jacobian(trajectory))
    Jz.sum_duplicates()
    return Jz


class L1Part:
    """A user or built-in l1 term: its residuals and their Jacobian chained through the
    prediction (an affine input term's Jacobian kept)."""

    def __init__(self, program: Program, term):
        self.program, self.term = program, term
        self._constant = None

    def residuals(self, point: Point) -> np.ndarray:
        """The residuals at the point."""
        return np.asarray(self.term.residuals(point.trajectory), dtype=float).reshape(-1)

    def jacobian(self, point: Point) -> sp.csr_matrix:
        """The residuals' Jacobian in z (CSR)."""
        if self._constant is not None:
            return self._constant
        Jz = _chained(self.program.problem, point.trajectory, self.term.jacobian)
        if self.term.affine and self.term.needs <= {"inputs"}:
            self._constant = Jz
        return Jz


def program_of(problem, extra_pairs: tuple = ()) -> Program:
    """The problem's :class:`Program`, built once per problem object (and per layout growth)."""
    key = ("_program", tuple(sorted(extra_pairs)))
    cache = problem.__dict__.setdefault("_programs", {})
    prog = cache.get(key)
    if prog is None:
        prog = Program(problem, extra_pairs)
        cache[key] = prog
    return prog
