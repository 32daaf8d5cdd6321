"""Reading and writing instance files and ``relaxmpc-result/1`` files (SPEC §6).

``relaxmpc-instance/1`` holds the paper's problems (SPEC §6). ``relaxmpc-instance/2`` holds
extended ones: the same keys plus the problem's extra parts by registered kind and parameters,
``costs`` and ``constraints`` (:data:`~relaxmpc.COSTS`, :data:`~relaxmpc.CONSTRAINTS`), ``model``
(:data:`~relaxmpc.MODELS`), ``input_limits`` (the problem's own limits), ``drift`` and
``follower_states``. Infinite bounds are stored as the strings ``"inf"`` and ``"-inf"``. A part
is stored only if rebuilding it from its stored parameters gives the same parameters again; one
that holds code (a user function, a CasADi expression) is refused by name. Plug-in kinds load
when their plug-in is (``--plugin``). A paper problem is still written as
``relaxmpc-instance/1``.
"""

from __future__ import annotations

import numbers
import os
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .io import atomic_write_bytes, atomic_write_text, dumps, parse_json, read_text
from .modelling.problems import CentroidMPC, DistanceMPC, MPCProblem

INSTANCE_FORMAT = "relaxmpc-instance/1"
EXTENDED_FORMAT = "relaxmpc-instance/2"
EXTENDED_KEYS = {"costs", "constraints", "model", "input_limits", "drift", "follower_states"}
RESULT_FORMAT = "relaxmpc-result/1"
KINDS = {"distance": DistanceMPC, "centroid": CentroidMPC}
COMMON_KEYS = {"format", "kind", "positions", "previous_inputs", "leader_inputs", "horizon", "sample_time",
               "weights", "limits", "input_set", "initial_guess"}
KIND_KEYS = {"distance": {"edges", "desired_distances", "desired_positions"}, "centroid": {"desired_positions"}}

__all__ = ["EXTENDED_FORMAT", "INSTANCE_FORMAT", "RESULT_FORMAT", "atomic_write_bytes", "atomic_write_text",
           "load_instance", "part_to_dict", "problem_from_dict", "problem_to_dict", "result_to_dict", "save_instance"]


def _plain(value, where: str):
    """A parameter value as JSON data (numbers, strings, lists), or an error naming it."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):  # strict JSON has no infinity: "inf" and "-inf" as strings
        value = float(value)
        return value if np.isfinite(value) else str(value)
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "biuf":
            raise InvalidInputError(where, f"an array of {value.dtype} cannot be stored")
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value.tolist())]
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise InvalidInputError(where, f"a {type(value).__name__} (code or an object) cannot be stored in an instance "
                                   "file")


def part_to_dict(part, registry, where: str) -> dict[str, Any]:
    """A registered term, constraint or model as ``{"kind": NAME, **parameters}``; refused by
    name when its class is not registered or a parameter cannot be stored faithfully."""
    import dataclasses

    from .registry import build_from

    names = [name for name in registry.names() if registry[name] is type(part)]
    if not names or not dataclasses.is_dataclass(part):
        raise InvalidInputError(where, f"a {type(part).__name__} is not a registered {registry.kind} kind: it cannot "
                                       "be stored (register its class, or keep the problem in Python)")
    data = {"kind": names[0]}
    for f in dataclasses.fields(part):
        if f.init:
            data[f.name] = _plain(getattr(part, f.name), f"{where}.{f.name}")
    try:
        again = build_from(registry, data, where)
    except InvalidInputError as exc:
        raise InvalidInputError(where, f"its stored parameters do not rebuild it ({exc.problem[:120]})") from None
    if {k: _plain(getattr(again, k), where) for k in data if k != "kind"} != {k: v for k, v in data.items()
                                                                              if k != "kind"}:
        raise InvalidInputError(where, f"{names[0]!r} does not rebuild to the same parameters; it cannot be stored")
    return data


def problem_to_dict(problem: MPCProblem) -> dict[str, Any]:
    """The instance-file dictionary of a problem: ``relaxmpc-instance/1`` for the paper's
    problems (SPEC §6), ``relaxmpc-instance/2`` when it has extra parts (module docstring)."""
    if not isinstance(problem, (DistanceMPC, CentroidMPC)) or problem.kind not in KINDS:
        raise InvalidInputError("problem", f"a {type(problem).__name__} is not a distance or centroid problem: only "
                                           "those fit an instance file")
    extended = not problem.is_paper_problem
    data: dict[str, Any] = {
        "format": EXTENDED_FORMAT if extended else INSTANCE_FORMAT,
        "kind": problem.kind,
        "positions": problem.positions.tolist(),
        "previous_inputs": problem.previous_inputs.tolist(),
        "leader_inputs": problem.leader_inputs.tolist(),
    }
    if isinstance(problem, DistanceMPC):
        data["edges"] = [list(e) for e in problem.edges]
        data["desired_distances"] = problem.desired_distances.tolist()
        n = problem.n_robots
        if problem.formation_positions is not None and len(problem.edges) < n * (n - 1) // 2:
            # a realization of a non-complete graph: loading then needs no search (an optional key)
            data["desired_positions"] = problem.formation_positions.tolist()
    else:
        data["desired_positions"] = problem.desired_positions.tolist()
    data.update({
        "horizon": {"prediction": problem.prediction_horizon, "control": problem.control_horizon},
        "sample_time": problem.sample_time,
        "weights": {"q": problem.q, "r": problem.r},
        "limits": {"v_lim": problem.v_lim, "a_lim": problem.a_lim},
        "input_set": problem.input_set,
    })
    if problem.initial_guess is not None:
        data["initial_guess"] = problem.initial_guess.tolist()
    if extended:
        data.update(_extended_parts(problem))
    return data


def _extended_parts(problem) -> dict[str, Any]:
    from .modelling.constraints import CONSTRAINTS
    from .modelling.models import MODELS, SingleIntegrator
    from .modelling.terms import COSTS

    out: dict[str, Any] = {}
    if problem.extra_costs:
        out["costs"] = [part_to_dict(t, COSTS, f"costs[{i}]") for i, t in enumerate(problem.extra_costs)]
    if problem.extra_constraints:
        out["constraints"] = [part_to_dict(c, CONSTRAINTS, f"constraints[{i}]")
                              for i, c in enumerate(problem.extra_constraints)]
    if problem.input_limits_override is not None:
        out["input_limits"] = part_to_dict(problem.input_limits_override, CONSTRAINTS, "input_limits")
    if type(problem.model) is not SingleIntegrator:
        out["model"] = part_to_dict(problem.model, MODELS, "model")
    if problem.drift is not None:
        out["drift"] = problem.drift.tolist()
    if problem.follower_states is not None:
        out["follower_states"] = problem.follower_states.tolist()
    return out


def _extended_fields(data: dict) -> dict[str, Any]:
    """The problem fields of an instance/2 file's extra parts."""
    from .modelling.constraints import CONSTRAINTS
    from .modelling.models import MODELS
    from .modelling.terms import COSTS
    from .registry import build_from

    fields: dict[str, Any] = {}
    for key, registry, target in (("costs", COSTS, "extra_costs"), ("constraints", CONSTRAINTS, "extra_constraints")):
        if key in data:
            if not isinstance(data[key], list):
                raise InvalidInputError(key, "must be a list of objects with a 'kind'")
            fields[target] = tuple(build_from(registry, item, f"{key}[{i}]") for i, item in enumerate(data[key]))
    if "input_limits" in data:
        fields["input_limits_override"] = build_from(CONSTRAINTS, data["input_limits"], "input_limits")
    if "model" in data:
        fields["model"] = build_from(MODELS, data["model"], "model")
    for key in ("drift", "follower_states"):
        if key in data:
            fields[key] = data[key]
    return fields


def _get(data: dict, key: str, where: str = "") -> Any:
    if not isinstance(data, dict):
        raise InvalidInputError(where.rstrip(".") or "instance", "must be a JSON object")
    if key not in data:
        raise InvalidInputError(f"{where}{key}", "is missing")
    return data[key]


def _table(data: dict, key: str, keys: set) -> dict:
    value = _get(data, key)
    if not isinstance(value, dict):
        raise InvalidInputError(key, "must be a JSON object")
    unknown = set(value) - keys
    if unknown:
        raise InvalidInputError(f"{key}.{sorted(unknown)[0]}", f"unknown key; known: {', '.join(sorted(keys))}")
    return value


def _real(value, field: str):
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InvalidInputError(field, f"must be a number, got {type(value).__name__}")
    return value


def _integer(value, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(field, f"must be an integer, got {value!r}"[:100])
    return int(value)


def problem_from_dict(data: dict[str, Any], require_rigid: bool = False) -> MPCProblem:
    """Build and validate a problem from an instance dictionary (a non-rigid graph warns, or
    raises with ``require_rigid``); unknown keys are refused."""
    if not isinstance(data, dict):
        raise InvalidInputError("instance", "must be a JSON object")
    fmt = data.get("format", INSTANCE_FORMAT)
    if fmt not in (INSTANCE_FORMAT, EXTENDED_FORMAT):
        raise InvalidInputError("format", f"expected {INSTANCE_FORMAT!r} or {EXTENDED_FORMAT!r}, got "
                                          f"{str(fmt)[:60]!r}")
    kind = _get(data, "kind")
    if not isinstance(kind, str) or kind not in KINDS:
        shown = kind if isinstance(kind, str) else type(kind).__name__
        raise InvalidInputError("kind", f"unknown kind {str(shown)[:40]!r}; available: {', '.join(KINDS)}")
    unknown = set(data) - COMMON_KEYS - KIND_KEYS[kind] - (EXTENDED_KEYS if fmt == EXTENDED_FORMAT else set())
    if unknown:
        raise InvalidInputError(sorted(unknown)[0], "unknown key for a "
                                                    f"{kind} instance (a typo? see SPEC §6)")
    horizon = _table(data, "horizon", {"prediction", "control"})
    weights = _table(data, "weights", {"q", "r"})
    limits = _table(data, "limits", {"v_lim", "a_lim"})
    input_set = data.get("input_set", "box")
    if not isinstance(input_set, str):
        raise InvalidInputError("input_set", f"must be a string, got {type(input_set).__name__}")
    common = dict(
        positions=_get(data, "positions"),
        previous_inputs=_get(data, "previous_inputs"),
        leader_inputs=_get(data, "leader_inputs"),
        prediction_horizon=_integer(_get(horizon, "prediction", "horizon."), "horizon.prediction"),
        control_horizon=_integer(_get(horizon, "control", "horizon."), "horizon.control"),
        sample_time=_real(_get(data, "sample_time"), "sample_time"),
        q=_real(_get(weights, "q", "weights."), "weights.q"),
        r=_real(_get(weights, "r", "weights."), "weights.r"),
        v_lim=_real(_get(limits, "v_lim", "limits."), "limits.v_lim"),
        a_lim=_real(_get(limits, "a_lim", "limits."), "limits.a_lim"),
        input_set=input_set,
        initial_guess=data.get("initial_guess"),
    )
    if fmt == EXTENDED_FORMAT:
        common.update(_extended_fields(data))
    if kind == "distance":
        edges = _get(data, "edges")
        if not isinstance(edges, list) or not all(isinstance(e, list) for e in edges):
            raise InvalidInputError("edges", "must be a list of [i, j] pairs")
        for index, e in enumerate(edges):
            if len(e) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in e):
                raise InvalidInputError(f"edges[{index}]", f"must be a pair of integers, got {str(e)[:40]}")
        return DistanceMPC(edges=tuple(map(tuple, edges)), desired_distances=_get(data, "desired_distances"),
                           require_rigid=require_rigid, formation_positions=data.get("desired_positions"), **common)
    return CentroidMPC(desired_positions=_get(data, "desired_positions"), **common)


def load_instance(path: str | os.PathLike, require_rigid: bool = False) -> MPCProblem:
    """Read a ``relaxmpc-instance/1`` or ``/2`` file; the problem class follows the file's ``kind``.

    Only regular files within the size limit are read (``relaxmpc.limits``), as strict JSON."""
    text = read_text(path, "path")
    return problem_from_dict(parse_json(text, repr(str(path))), require_rigid)


def save_instance(problem: MPCProblem, path: str | os.PathLike) -> None:
    """Write a problem as an instance file (atomically): ``relaxmpc-instance/1`` for the paper's
    problems, ``relaxmpc-instance/2`` with its extra parts (refused by name when one cannot be
    stored)."""
    if not isinstance(path, (str, os.PathLike)):
        raise InvalidInputError("path", f"must be a file path, got {type(path).__name__}")
    atomic_write_text(path, dumps(problem_to_dict(problem), indent=1) + "\n")


def result_to_dict(result) -> dict[str, Any]:
    """A solve result as a ``relaxmpc-result/1`` dictionary (SPEC §6; non-finite numbers are
    null)."""
    return {
        "format": RESULT_FORMAT,
        "status": result.status,
        "objective": float(result.objective),
        "inputs": np.asarray(result.inputs).tolist(),
        "iterations": int(result.iterations),
        "solve_time_s": float(result.solve_time),
        "wall_time_s": float(result.wall_time),
        "method": result.method,
        "solver": result.solver,
        "qp_iterations": int(result.qp_iterations),
        "message": result.message,
    }
