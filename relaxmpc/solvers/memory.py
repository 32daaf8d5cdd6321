"""The memory a solve needs, estimated from the problem's structure before the method runs.

:func:`~relaxmpc.solve` checks the estimate against ``max_memory_gb``
(:class:`~relaxmpc.limits.Limits`) for the method and route it is about to run, so a problem that
would exhaust the machine is refused with :class:`~relaxmpc.errors.ResourceLimitError` (exit 2 on
the command line) instead of swapping or being killed. The model counts what each family of
methods allocates, from the block layout of the decision vector (``F`` followers, blocks of
``b = nu Nc`` variables, ``F + n_off`` Hessian blocks with the factorization's fill), the cost
pairs ``E`` over the horizon ``Np`` and the constraint rows:

``"structured"`` (SCP and ``qp`` on the ``block`` routes)
    the compiled loop's Hessian, factor and work blocks (6 block arrays) plus per-pair
    sensitivities and the linearized rows;
``"sparse"`` (the same methods on a sparse QP route: PIQP, Clarabel, OSQP, DAQP)
    the above plus the route's sparse KKT matrix, its factor and the solver's workspace (60 block
    arrays: Clarabel reserves 37 on the centroid QP);
``"cvxpy"`` (``cvxpy-*`` routes, ``scp-relaxed``)
    a dense prediction Jacobian and dense n x n matrices, as CVXPY's canonicalization forms them;
``"nlp"`` (IPOPT, FATROP, Gurobi, SCIP)
    the symbolic expression graph (about 600 words per pair, step and block variable, measured
    with CasADi) and the sparse Hessian of the Lagrangian;
``"dense"`` (SLSQP)
    SciPy's dense n x n workspace and dense constraint Jacobians.

The coefficients were measured (peak resident memory of one solve after a warm-up) on centroid
fleets, grid and complete-graph distance fleets and long horizons, and hold as upper bounds of the
virtual memory a solve adds (``benchmarks/memory/``; a test runs a solve just inside a limit under
an address-space limit, and one just outside it).
"""

from __future__ import annotations

from ..errors import ResourceLimitError
from ..limits import LIMITS
from ..qp.routes import ROUTES

WORD = 8.0
BASE = 64 * 2**20  # buffers, Python objects and the program itself at any size
FAMILIES = ("structured", "sparse", "cvxpy", "nlp", "dense", "data")


def sizes(problem) -> dict:
    """The structural counts the model uses (from the problem's evaluation program)."""
    from ..evaluation.program import program_of

    prog = program_of(problem)
    lay = prog.layout
    return {"N": prog.N, "Np": prog.Np, "F": lay.n_followers, "b": lay.block, "n": lay.n,
            "blocks": lay.n_followers + lay.n_off, "pairs": len(prog.costs[-3]),  # the pair terms' edges
            "row_nnz": int(prog.row_nnz), "rows": int(prog.n_compiled_rows), "states": int(problem.model.state_dim)}


_ESTIMATES: dict = {}  # bytes by (problem shape, family): a closed loop's samples share one


def _lower_sizes(problem) -> dict:
    """Counts that bound the program's from below, read from the terms without building it: the
    pairs the terms couple (every follower pair for the centroid term), no fill."""
    from ..modelling.terms import CentroidTracking

    N, F, Np = problem.n_robots, problem.n_followers, problem.prediction_horizon
    pairs = sum(len(getattr(term, "edges", ()) or ()) for term in problem.costs)
    coupled = F * (F - 1) // 2 if any(isinstance(t, CentroidTracking) for t in problem.costs) else pairs
    return {"N": N, "Np": Np, "F": F, "b": problem.n_inputs * problem.control_horizon, "n": problem.n_vars,
            "blocks": F + min(coupled, F * (F - 1) // 2), "pairs": pairs, "row_nnz": 0, "rows": 0,
            "states": int(problem.model.state_dim), "lower": True}


def estimated_bytes(problem, family: str) -> float:
    """The estimated memory (bytes) a solve of ``problem`` by a method of ``family`` adds. When
    counts read from the terms alone already exceed the limit, that lower estimate is returned
    and the evaluation program (itself large then) is not built."""
    key = (problem.shape_key(), family)
    found = _ESTIMATES.get(key)
    if found is not None:
        return found
    lower = _bytes(_lower_sizes(problem), family)
    if lower > LIMITS.max_memory_gb * 2**30:
        return lower
    found = _bytes(sizes(problem), family)
    if len(_ESTIMATES) > 1024:
        _ESTIMATES.clear()
    _ESTIMATES[key] = found
    return found


def _bytes(s: dict, family: str) -> float:
    b, Np, n = s["b"], s["Np"], s["n"]
    block_array = WORD * s["blocks"] * b * b
    data = WORD * (s["pairs"] * Np * (2 * b + 8) * 3 + s["N"] * Np * max(s["states"], 2) * 40) \
        + 2 * 16.0 * s["row_nnz"]
    if family == "structured":
        return BASE + 6 * block_array + data
    if family == "sparse":
        return BASE + 60 * block_array + data
    if family == "cvxpy":
        return BASE + WORD * (3.0 * n * n + 2 * s["N"] * Np * n + s["rows"] * n) + data
    if family == "nlp":
        return BASE + WORD * 600.0 * (s["pairs"] + s["N"]) * Np * b + 8 * block_array + data
    if family == "dense":
        return BASE + WORD * (4.0 * n * n + 2 * s["rows"] * n) + data
    return BASE + data


def family_of(entry, route: str | None) -> str:
    """The memory family of a method entry with a QP route (``None``: its default)."""
    family = getattr(entry, "memory", "data")
    if family == "structured" and route is not None:
        if route.startswith("cvxpy"):
            return "cvxpy"
        if not ROUTES[route].compiled and route != "block":
            return "sparse"
    return family


def relaxation_bytes(problem, relaxation: str) -> float:
    """The estimated memory of a bound: its moment matrix (``n + 1`` rows for the Shor
    relaxations, ``(n + 1)(n + 2) / 2`` for ``moment2``), densely canonicalized by CVXPY for the
    SDP solver (about 40 copies)."""
    n = problem.n_vars
    m = (n + 1) * (n + 2) / 2 if relaxation == "moment2" else n + 1
    return BASE + WORD * 40.0 * m * m + WORD * 3.0 * n * n


def check(problem, entry, route: str | None) -> None:
    """Refuse a solve whose estimated memory exceeds ``max_memory_gb``."""
    refuse_above(estimated_bytes(problem, family_of(entry, route)), f"solving this problem with {entry.name!r}")


def refuse_above(need: float, what: str) -> None:
    """Raise :class:`~relaxmpc.errors.ResourceLimitError` if ``need`` bytes exceed the limit."""
    if need > LIMITS.max_memory_gb * 2**30:
        raise ResourceLimitError("positions", f"{what} needs an estimated {need / 2**30:.3g} GiB, more than the "
                                              f"limit of {LIMITS.max_memory_gb:g} GiB (relaxmpc.set_limits or "
                                              "RELAXMPC_LIMITS=max_memory_gb=...)")
