"""The MPC as a CasADi NLP built from the problem's own parts (model, cost terms, constraints),
for the IPOPT reference: every term and constraint gives a CasADi expression, or is evaluated
through a callback with its Jacobian (first derivatives only: IPOPT then uses a limited-memory
Hessian).

The NLP is built once per problem structure with all data as parameters
``p = [P0, u_prev_F, u_L, Te, drift, follower states, term parameters..., constraint parameters...]``.
Its variables are ``x = (z, s)``: the inputs z, then one slack per residual of each l1 term, which
enters as ``weight * Σ s`` with the rows ``r - s <= 0`` and ``-r - s <= 0`` after the constraints
(:func:`start` and :func:`inputs` convert between z and x).
"""

from __future__ import annotations

import atexit
import math
import threading
import time
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from ..errors import SolverNotFoundError
from ..modelling.constraints import InputLimits
from ..modelling.models import SingleIntegrator, applied_index, integrator_sensitivity
from ..modelling.terms import L1Cost, LeastSquaresCost, SmoothCost


def casadi():
    """The ``casadi`` module, or :class:`~relaxmpc.SolverNotFoundError` with the install hint."""
    try:
        import casadi as ca
    except ImportError:  # pragma: no cover - exercised only without the extra
        raise SolverNotFoundError("CasADi is not installed: pip install 'relaxmpc[ipopt]'") from None
    return ca


@dataclass
class SymbolicTrajectory:
    """The prediction as CasADi expressions, in the layouts of :class:`~relaxmpc.modelling.models.Trajectory`
    (flattened): ``positions`` ``(Np*N*2)`` ordered (k, i, d), ``states`` ``(Np*F*nx)``,
    ``inputs`` and ``increments`` ``(n)``. ``problem`` is a numeric problem of the same shape."""

    positions: object
    states: object
    inputs: object
    increments: object
    n_robots: int
    prediction_horizon: int
    control_horizon: int
    problem: object

    def position(self, k: int, i: int):
        """Robot i's position at step k + 1 (k = 0..Np-1)."""
        base = (k * self.n_robots + i) * 2
        return self.positions[base:base + 2]


def parameters(problem) -> np.ndarray:
    """The numeric parameter vector of ``problem`` (see the module docstring)."""
    drift = np.zeros((problem.n_robots, 2)) if problem.drift is None else problem.drift
    parts = [problem.positions.ravel(), problem.previous_inputs[1:].ravel(), problem.leader_inputs.ravel(),
             [problem.sample_time], drift.ravel(), problem.initial_states.ravel()]
    parts += [t.parameters() for t in problem.costs]
    parts += [c.parameters() for c in problem.constraints if not isinstance(c, InputLimits)]
    return np.concatenate([np.asarray(p, dtype=float).ravel() for p in parts])


def symbolic_prediction(problem, z, p):
    """A :class:`SymbolicTrajectory` of ``problem``'s shape from symbols z and the parameters p,
    plus the offset of the term parameters in p."""
    ca = casadi()
    N, F, Np, Nc = problem.n_robots, problem.n_followers, problem.prediction_horizon, problem.control_horizon
    nu, nx, model = problem.n_inputs, problem.model.state_dim, problem.model
    o = 0
    P0 = p[o:o + 2 * N]
    o += 2 * N
    prev = p[o:o + F * nu]
    o += F * nu
    uL = p[o:o + 2 * Np]
    o += 2 * Np
    Te = p[o]
    o += 1
    drift = p[o:o + 2 * N]
    o += 2 * N
    x0 = p[o:o + F * nx]
    o += F * nx
    d0 = ca.vertcat(prev, ca.DM.zeros(problem.n_vars - F * nu))
    D = ca.DM(sp.csc_matrix(problem.increment_matrix))
    increments = ca.mtimes(D, z) - d0
    leader = []
    pos = P0[0:2]
    for k in range(Np):
        pos = pos + Te * (uL[2 * k:2 * k + 2] + drift[0:2])
        leader.append(pos)
    if isinstance(model, SingleIntegrator):
        G = ca.DM(sp.csc_matrix(integrator_sensitivity(Np, Nc, F, 1.0)))  # (Np*F*2, n), Te factored out
        moved = Te * ca.mtimes(G, z)
        follower_states = []
        for k in range(Np):
            block = []
            for f in range(F):
                base = (k * F + f) * 2
                block.append(x0[2 * f:2 * f + 2] + moved[base:base + 2] + (k + 1) * Te * drift[2 * (f + 1):2 * (f + 2)])
            follower_states.append(block)
    else:
        index = applied_index(Np, Nc)
        current = [x0[nx * f:nx * (f + 1)] for f in range(F)]
        follower_states = []
        for k in range(Np):
            j = int(index[k])
            block = []
            for f in range(F):
                u = z[(j * F + f) * nu:(j * F + f + 1) * nu]
                nxt = model.casadi_step(current[f], u, Te)
                nxt = ca.vertcat(nxt[0:2] + Te * drift[2 * (f + 1):2 * (f + 2)], nxt[2:]) if nx > 2 else \
                    nxt + Te * drift[2 * (f + 1):2 * (f + 2)]
                block.append(nxt)
            current = block
            follower_states.append(block)
    positions = []
    states = []
    for k in range(Np):
        positions.append(leader[k])
        for f in range(F):
            positions.append(follower_states[k][f][0:2])
            states.append(follower_states[k][f])
    sym = SymbolicTrajectory(ca.vertcat(*positions), ca.vertcat(*states), z, increments, N, Np, Nc, problem)
    return sym, o


def _callback_class():
    ca = casadi()

    class TermCallback(ca.Callback):
        """A term's residuals (or a constraint's values) in z, evaluated in Python, with the
        Jacobian as a second callback."""

        def __init__(self, name, function, jacobian, n, m, opts=None):
            ca.Callback.__init__(self)
            self.function, self.jacobian_function, self.n, self.m = function, jacobian, n, m
            self.problem = None
            self._jac = None
            self.construct(name, opts or {})

        def get_n_in(self):
            return 1

        def get_n_out(self):
            return 1

        def get_sparsity_in(self, i):
            return ca.Sparsity.dense(self.n, 1)

        def get_sparsity_out(self, i):
            return ca.Sparsity.dense(self.m, 1)

        def eval(self, args):
            z = np.array(args[0]).reshape(-1)
            return [ca.DM(self.function(self.problem, z))]

        def has_jacobian(self):
            return True

        def get_jacobian(self, name, inames, onames, opts):
            owner = self

            class Jacobian(ca.Callback):
                def __init__(self):
                    ca.Callback.__init__(self)
                    self.construct(name, opts)

                def get_n_in(self):
                    return 2

                def get_n_out(self):
                    return 1

                def get_sparsity_in(self, i):
                    return ca.Sparsity.dense(owner.n, 1) if i == 0 else ca.Sparsity.dense(owner.m, 1)

                def get_sparsity_out(self, i):
                    return ca.Sparsity.dense(owner.m, owner.n)

                def eval(self, args):
                    z = np.array(args[0]).reshape(-1)
                    return [ca.DM(owner.jacobian_function(owner.problem, z))]

            self._jac = Jacobian()
            return self._jac

    return TermCallback


def _term_residuals(term):
    def fn(problem, z):
        return term.residuals(problem.predict(z))

    def jac(problem, z):
        t = problem.predict(z)
        return problem.chain(t, term.jacobian(t)).toarray()

    return fn, jac


def _constraint_values(con):
    def fn(problem, z):
        return con.values(problem.predict(z))

    def jac(problem, z):
        t = problem.predict(z)
        return problem.chain(t, con.jacobian(t)).toarray()

    return fn, jac


@dataclass
class NLP:
    """A built NLP: the CasADi solver and what each solve needs."""

    solver: object
    callbacks: list
    uses_callbacks: bool
    clock: object = None

    def bind(self, problem, deadline: float = math.inf) -> None:
        """Point the NLP's callbacks (user terms without a CasADi expression) at ``problem``, and
        its deadline (``time.perf_counter`` seconds; an NLP built timed stops there)."""
        for cb in self.callbacks:
            cb.problem = problem
        if self.clock is not None:
            self.clock.deadline = deadline


def bounds(problem):
    """``(lbx, ubx, lbg, ubg)`` of the NLP (input limits as bounds and rate rows, or as
    quadratic rows for the norm set; other constraints ``<= 0``)."""
    n = problem.n_vars
    lim = problem.input_limits
    lbx, ubx = np.full(n, -np.inf), np.full(n, np.inf)
    lbg, ubg = [], []
    if lim is not None:
        if lim.set == "box":
            lbx, ubx, rho = lim.tiled(problem)
            lbg.append(-rho)
            ubg.append(rho)
        else:
            lbg.append(np.full(n, -np.inf))
            ubg.append(np.concatenate(lim.cone_limits(problem)) ** 2)
    l1 = _l1_sizes(problem)
    for size in _constraint_sizes(problem) + [2 * m for m in l1]:
        lbg.append(np.full(size, -np.inf))
        ubg.append(np.zeros(size))
    slacks = sum(l1)
    if slacks:
        lbx = np.concatenate([lbx, np.zeros(slacks)])
        ubx = np.concatenate([ubx, np.full(slacks, np.inf)])
    cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
    return lbx, ubx, cat(lbg), cat(ubg)


def _l1_sizes(problem) -> list[int]:
    """The number of residuals of each l1 term (one slack each)."""
    terms = [t for t in problem.costs if isinstance(t, L1Cost)]
    if not terms:
        return []
    t = problem.predict(np.zeros(problem.n_vars))
    return [len(term.residuals(t)) for term in terms]


def start(problem, z0: np.ndarray) -> np.ndarray:
    """The NLP's x from inputs z0: the l1 slacks at ``|r(z0)|`` (their least feasible values)."""
    z0 = np.asarray(z0, dtype=float).reshape(-1)
    terms = [t for t in problem.costs if isinstance(t, L1Cost)]
    if not terms:
        return z0
    t = problem.predict(z0)
    return np.concatenate([z0] + [np.abs(np.asarray(term.residuals(t), dtype=float).reshape(-1)) for term in terms])


def inputs(problem, x) -> np.ndarray:
    """The inputs z of an NLP solution x."""
    return np.array(x, dtype=float).reshape(-1)[: problem.n_vars]


def _constraint_sizes(problem) -> list[int]:
    t = problem.predict(np.zeros(problem.n_vars))
    return [len(c.values(t)) for c in problem.constraints if not isinstance(c, InputLimits)]


def build(problem, plugin: str, tol: float, max_iterations: int, deadline: float = math.inf) -> NLP | None:
    """The NLP of ``problem`` for ``plugin`` ("ipopt"), cached by structure.

    With a finite ``deadline`` (``time.perf_counter`` seconds) IPOPT checks the deadline given to
    :meth:`NLP.bind` after every iteration, and the build itself is bounded: it runs in a thread
    (CasADi's construction releases the GIL), and ``None`` is returned if it is not done by the
    deadline. It then completes in the background and is cached for the next call."""
    timed = deadline < math.inf
    key = (problem.shape_key(), plugin, tol, max_iterations, timed)
    if not timed:
        return _build(key, problem)
    with _PENDING_LOCK:
        pending = _PENDING.get(key)
        if pending is None:
            outcome: dict = {}

            def work():
                try:
                    outcome["nlp"] = _build(key, problem)
                except BaseException as exc:  # handed to the caller that waits for it
                    outcome["error"] = exc

            thread = threading.Thread(target=work, name="relaxmpc-nlp-build", daemon=True)
            pending = _PENDING[key] = (thread, outcome)
            thread.start()
    thread, outcome = pending
    thread.join(max(0.0, deadline - time.perf_counter()))
    if thread.is_alive():
        return None
    with _PENDING_LOCK:
        if _PENDING.get(key) is pending:
            del _PENDING[key]
    if "error" in outcome:
        raise outcome["error"]
    return outcome["nlp"]


_PENDING: dict = {}  # builds under way in a thread, by key
_PENDING_LOCK = threading.Lock()


@atexit.register
def _finish_pending() -> None:
    """Let a build left running by a time limit end before the interpreter does (CasADi aborts
    the process if its objects are torn down under a running construction)."""
    with _PENDING_LOCK:
        threads = [thread for thread, _ in _PENDING.values()]
    for thread in threads:
        thread.join()


def _deadline_class():
    ca = casadi()

    class DeadlineCallback(ca.Callback):
        """IPOPT's iteration callback: asks it to stop once ``deadline`` has passed."""

        def __init__(self, n, m, n_params):
            ca.Callback.__init__(self)
            self.sizes = {"x": n, "lam_x": n, "g": m, "lam_g": m, "f": 1, "lam_p": n_params}
            self.deadline = math.inf
            self.construct("relaxmpc_deadline", {})

        def get_n_in(self):
            return ca.nlpsol_n_out()

        def get_n_out(self):
            return 1

        def get_name_in(self, i):
            return ca.nlpsol_out(i)

        def get_name_out(self, i):
            return "stop"

        def get_sparsity_in(self, i):
            size = self.sizes.get(ca.nlpsol_out(i), 0)
            return ca.Sparsity.dense(size) if size else ca.Sparsity(0, 0)

        def eval(self, arg):
            return [1 if time.perf_counter() > self.deadline else 0]

    return DeadlineCallback


def _build(key, problem):
    return _cached(key, _Holder(problem))


class _Holder:
    """Carries the first problem of a structure into the cache without being part of the key."""

    def __init__(self, problem):
        self.problem = problem

    def __hash__(self):
        return 0

    def __eq__(self, other):
        return isinstance(other, _Holder)


class _NeedsCallback(Exception):
    """A part without a CasADi expression: the NLP is built again in MX, with callbacks."""


@lru_cache(maxsize=32)
def _cached(key, holder) -> NLP:
    ca = casadi()
    problem = holder.problem
    _, plugin, tol, max_iterations, timed = key
    try:
        nlp, callbacks = _formulate(problem, ca.SX, allow_callbacks=False)
    except _NeedsCallback:
        nlp, callbacks = _formulate(problem, ca.MX, allow_callbacks=True)
    if plugin == "ipopt":
        # bound_relax_factor 0: IPOPT otherwise relaxes the rate constraints by 1e-8 and reports
        # objectives below the exact optimum (seen: 5e-7 below the centroid QP)
        options = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": tol,
                   "ipopt.bound_relax_factor": 0.0, "ipopt.max_iter": max_iterations}
        if timed:
            lbx, _, lbg, _ = bounds(problem)
            clock = _deadline_class()(len(lbx), len(lbg), len(parameters(problem)))
            options["iteration_callback"] = clock
        if callbacks:
            options["ipopt.hessian_approximation"] = "limited-memory"
    else:
        options = {"print_time": 0, "structure_detection": "none", "fatrop.print_level": 0, "fatrop.tol": tol,
                   "fatrop.max_iter": max_iterations}
    solver = ca.nlpsol(f"relaxmpc_{plugin}", plugin, nlp, options)
    return NLP(solver, callbacks, bool(callbacks), options.get("iteration_callback"))


def _formulate(problem, Sym, allow_callbacks: bool):
    """The NLP dictionary of ``problem`` in CasADi symbols of type ``Sym`` (SX, or MX when a part
    is evaluated through a callback)."""
    ca = casadi()
    n = problem.n_vars
    z = Sym.sym("z", n)
    p = Sym.sym("p", len(parameters(problem)))
    sym, offset = symbolic_prediction(problem, z, p)
    callbacks = []

    def callback(name, fn, jac, m):
        if not allow_callbacks:
            raise _NeedsCallback
        cb = _callback_class()(name, fn, jac, n, m)
        callbacks.append(cb)
        return cb(z)

    J = 0
    slacks, l1_rows = [], []
    for index, term in enumerate(problem.costs):
        size = len(term.parameters())
        params = p[offset:offset + size]
        offset += size
        if isinstance(term, L1Cost):  # by slack variables: -s <= r <= s, cost w Σ s
            expr = term.casadi_residuals(sym, params)
            m = len(term.residuals(problem.predict(np.zeros(n))))
            if expr is None:
                fn, jac = _term_residuals(term)
                expr = callback(f"term{index}", fn, jac, m)
            s = Sym.sym(f"s{index}", m)
            slacks.append(s)
            J = J + term.casadi_weight(params) * ca.sum1(s)
            l1_rows.append(ca.vertcat(expr - s, -expr - s))
        elif isinstance(term, LeastSquaresCost):
            expr = term.casadi_residuals(sym, params)
            weight = term.casadi_weight(params) if hasattr(term, "casadi_weight") else term.weight
            if expr is None:
                fn, jac = _term_residuals(term)
                expr = callback(f"term{index}", fn, jac, len(term.residuals(problem.predict(np.zeros(n)))))
            J = J + weight * ca.sumsqr(expr)
        elif isinstance(term, SmoothCost):
            expr = term.casadi_value(sym, params)
            if expr is None:
                raise SolverNotFoundError(f"ipopt: {term.describe()} gives no CasADi expression (casadi_function)")
            J = J + expr
    g = []
    lim = problem.input_limits
    if lim is not None:
        if lim.set == "box":
            g.append(sym.increments)
        else:
            g.append(ca.vertcat(z[0::2] ** 2 + z[1::2] ** 2, sym.increments[0::2] ** 2 + sym.increments[1::2] ** 2))
    for index, con in enumerate(c for c in problem.constraints if not isinstance(c, InputLimits)):
        size = len(con.parameters())
        params = p[offset:offset + size]
        offset += size
        expr = con.casadi_values(sym, params)
        if expr is None:
            fn, jac = _constraint_values(con)
            expr = callback(f"constraint{index}", fn, jac, len(con.values(problem.predict(np.zeros(n)))))
        g.append(expr)
    g += l1_rows
    x = ca.vertcat(z, *slacks) if slacks else z
    nlp = {"x": x, "p": p, "f": J, "g": ca.vertcat(*g) if g else Sym(0, 1)}
    return nlp, callbacks
