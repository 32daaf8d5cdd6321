"""What a method, QP route or relaxation can honour, declared as data and checked against a
problem before any work starts (as cvxpy's solvers declare their capabilities)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

from ..errors import InvalidInputError

WHY_KEYS = frozenset({"model", "costs", "constraints", "input_set"})


def _names(values) -> frozenset | None:
    return None if values is None else frozenset(values)


@dataclass(frozen=True)
class Capabilities:
    """The problems a method accepts.

    Parameters
    ----------
    models : set of str, optional
        Model names (``Model.name``); None: any model.
    costs : set of str, optional
        Cost-term kinds (``CostTerm.kind``); None: any term of ``forms``.
    forms : set of str
        Term forms accepted (``"least-squares"``, ``"smooth"``, ``"l1"``); default the two smooth
        forms.
    constraints : set of str, optional
        Constraint kinds; None: any.
    input_sets : set of str
        ``"box"`` and/or ``"norm"``.
    convex_only : bool
        Only convex QPs (affine model, affine least-squares terms, linear constraints).
    custom_evaluation : bool
        Honours a problem subclass that overrides ``objective``/``gradient`` (it calls them);
        methods that read the terms refuse such a subclass.
    requires_casadi : bool
        Needs a CasADi expression of the model's step (the IPOPT/FATROP references).
    check : callable, optional
        ``check(problem) -> list of str``: further reasons to refuse.
    why : mapping, optional
        Why each kind of part is refused, added to the refusal: keys ``"model"``, ``"costs"``,
        ``"constraints"``, ``"input_set"`` (e.g. ``{"input_set": "no cones in its QPs"}``).
    """

    models: frozenset | None = None
    costs: frozenset | None = None
    forms: frozenset = frozenset({"least-squares", "smooth"})
    constraints: frozenset | None = None
    input_sets: frozenset = frozenset({"box", "norm"})
    convex_only: bool = False
    custom_evaluation: bool = False
    requires_casadi: bool = False
    check: Callable | None = None
    why: Mapping | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        for name in ("models", "costs", "constraints"):
            object.__setattr__(self, name, _names(getattr(self, name)))
        object.__setattr__(self, "forms", frozenset(self.forms))
        object.__setattr__(self, "input_sets", frozenset(self.input_sets))
        unknown = set(self.why or {}) - WHY_KEYS
        if unknown:
            raise InvalidInputError("why", f"unknown keys {sorted(unknown)}; known: {sorted(WHY_KEYS)}")
        object.__setattr__(self, "why", MappingProxyType(dict(self.why or {})))

    def _because(self, key: str, text: str) -> str:
        return f"{text} ({self.why[key]})" if key in self.why else text

    def unsupported(self, problem) -> list[str]:
        """What of ``problem`` this cannot honour (empty: everything is supported)."""
        out = []
        custom = problem.custom_evaluation()
        if custom and not self.custom_evaluation:
            out.append(f"{type(problem).__name__} overrides {', '.join(custom)} (this method evaluates the cost "
                       "terms and would bypass it; add a cost term instead, or use method 'slsqp')")
        model = problem.model
        if self.models is not None and model.name not in self.models:
            out.append(self._because("model", f"model {model.name!r}"))
        if self.requires_casadi and not _has_casadi_step(model):
            out.append(f"model {model.name!r} without a CasADi step")
        for term in problem.costs:
            if term.form == "l1" and "l1" not in self.forms:
                out.append(f"{term.describe()} (nonsmooth: this method needs a smooth objective; the SCP methods "
                           "take an l1 term exactly, by slack variables in each step QP)")
            elif term.form not in self.forms or (self.costs is not None and term.kind not in self.costs):
                out.append(self._because("costs", term.describe()))
        for con in problem.constraints:
            if self.constraints is not None and con.kind not in self.constraints:
                out.append(self._because("constraints", con.describe()))
        if problem.input_set not in self.input_sets:
            out.append(self._because("input_set", f"input_set {problem.input_set!r}"))
        if self.convex_only and not custom and not problem.nonsmooth_terms() and not problem.is_quadratic():
            out.append("a nonconvex problem (this method solves convex QPs only: affine model, affine "
                       "least-squares terms, linear constraints)")
        if self.check is not None:
            out += list(self.check(problem))
        return list(dict.fromkeys(out))


def _has_casadi_step(model) -> bool:
    try:
        import casadi as ca
    except ImportError:  # pragma: no cover
        return False
    try:
        x = ca.SX.sym("x", model.state_dim)
        u = ca.SX.sym("u", model.input_dim)
        return model.casadi_step(x, u, 0.1) is not None
    except Exception:  # noqa: BLE001 - a model whose step fails symbolically has none
        return False


ANY = Capabilities()
"""Accepts every problem built from terms (the default for user methods)."""

GLOBAL_QCQP = Capabilities(
    models={"single-integrator"}, costs={"distance", "input-rate", "input-magnitude"}, forms={"least-squares"},
    constraints={"input-limits"}, input_sets={"box"},
    why={"model": "the QCQP predicts single-integrator followers", "costs": "the QCQP is built from the distance, "
         "input-rate and input-magnitude terms only", "constraints": "the QCQP holds the input limits only",
         "input_set": "the QCQP has box limits only"})
"""What the global solvers' QCQP (:mod:`relaxmpc.solvers.global_`) is built from: the methods
``gurobi`` and ``scip`` and their dual bounds."""
