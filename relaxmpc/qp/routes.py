"""The registry of QP routes, what each accepts, and the per-caller store of set-up solvers.

A route name means one thing on every problem: ``daqp``, ``piqp``, ``clarabel`` and ``osqp`` solve
with that library through its own API, ``cvxpy-*`` through CVXPY (the readable reference), and the
compiled methods on the block layout have their own names (``block-activeset``, ``block-dual``,
``block-ipm``, and ``block``, their chain). Each declares what it accepts, and
:func:`relaxmpc.solve` refuses a route that cannot solve a problem's step QPs, naming why.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..errors import UnsupportedProblemError
from ..registry import Registry


@dataclass(frozen=True)
class Route:
    """A registered QP route.

    Attributes
    ----------
    name : str
    factory : callable
        ``factory() -> solver`` with ``solver.solve(qp: StepQP) -> QPResult``, one per caller and
        QP shape (set up once, updated in place).
    description : str
    cones : bool
        Accepts second-order cones (the "norm" input set).
    general_rows : bool
        Accepts rows beyond the bounds and rate rows (linearized constraints).
    soft_rows : str
        ``"slack"``: solves the soft rows' penalty QP exactly (slack variables);
        ``"hard-first"``: solves it when the hard rows have a solution with multipliers below the
        penalty (the common case from a feasible iterate), and otherwise reports the QP as not
        solved so that the caller's fallback takes it;
        ``"penalty"``: hard first, then the penalty QP of the constraint rows exactly (an
        interior-point method on the soft rows, polished); an l1 cost term's rows as
        ``"hard-first"``.
    max_vars : int or None
        The largest number of variables it accepts.
    needs_definite : bool
        Needs a positive definite Hessian (the SCP models always give one).
    compiled : bool
        A compiled method on the block layout (runs inside the compiled SCP loop).
    fallback : str or None
        The route a QP goes to when this one declines or fails (the chain ``block``: ``piqp``).
    reference : bool
        A readable reference route (CVXPY), for tests and comparisons.
    """

    name: str
    factory: Callable
    description: str
    cones: bool = False
    general_rows: bool = True
    soft_rows: str = "slack"
    max_vars: int | None = None
    needs_definite: bool = False
    compiled: bool = False
    fallback: str | None = None
    reference: bool = False
    methods: int = 0

    def unsupported(self, needs_cones: bool = False, n_vars: int = 0, has_rows: bool = False,
                    cost_rows: bool = False) -> list[str]:
        """What of a problem's step QPs this route cannot solve (empty when it can); ``cost_rows``:
        the problem has an l1 cost term (soft rows that are never hard)."""
        out = []
        if cost_rows and self.soft_rows != "slack" and self.fallback is None:
            out.append("an l1 cost term (its slack rows are never hard; route 'block' hands them to its fallback)")
        if needs_cones and not self.cones:
            out.append("second-order cones (input_set 'norm')")
        if has_rows and not self.general_rows:
            out.append("constraint rows beyond the input limits")
        if self.max_vars is not None and n_vars > self.max_vars:
            out.append(f"{n_vars} variables (at most {self.max_vars})")
        return out


_RENAMED = {"native-daqp": "'daqp' solves with DAQP; 'block' is the compiled chain",
            "native-piqp": "'piqp' solves with PIQP; 'block' is the compiled chain (the old fast path)",
            "native-clarabel": "'clarabel' solves with Clarabel"}

ROUTES: Registry = Registry("backend", renamed=_RENAMED)
"""QP routes by name (``backend=`` of :func:`relaxmpc.solve`)."""


def default_route(needs_cones: bool) -> str:
    """The default: the compiled chain (``block``, falling back to PIQP); Clarabel for cones."""
    return "clarabel" if needs_cones else "block"


def check_route(name: str, needs_cones: bool = False, n_vars: int = 0, has_rows: bool = False,
                cost_rows: bool = False) -> Route:
    """The route called ``name``, refusing what it cannot solve."""
    route = ROUTES[name]
    parts = route.unsupported(needs_cones, n_vars, has_rows, cost_rows)
    if parts:
        raise UnsupportedProblemError(name, parts)
    return route


_SHARED: dict = {}


def get_solver(name: str, key: tuple, workspace: dict | None = None):
    """The solver object of route ``name`` for QPs of shape ``key``, built once and kept in
    ``workspace`` (default: a bounded process-wide store), so that it is updated in place."""
    store = _SHARED if workspace is None else workspace
    full = ("qp-route", name, key)
    if full not in store:
        if store is _SHARED and len(_SHARED) >= 128:
            _SHARED.clear()
        store[full] = ROUTES[name].factory()
    return store[full]
