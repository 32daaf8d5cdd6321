"""Reading and writing ``relaxmpc-instance/1`` and ``relaxmpc-result/1`` files (SPEC §6)."""

from __future__ import annotations

import numbers
import os
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .io import atomic_write_bytes, atomic_write_text, dumps, parse_json, read_text
from .modelling.problems import CentroidMPC, DistanceMPC, MPCProblem

INSTANCE_FORMAT = "relaxmpc-instance/1"
RESULT_FORMAT = "relaxmpc-result/1"
KINDS = {"distance": DistanceMPC, "centroid": CentroidMPC}
COMMON_KEYS = {"format", "kind", "positions", "previous_inputs", "leader_inputs", "horizon", "sample_time",
               "weights", "limits", "input_set", "initial_guess"}
KIND_KEYS = {"distance": {"edges", "desired_distances", "desired_positions"}, "centroid": {"desired_positions"}}

__all__ = ["INSTANCE_FORMAT", "RESULT_FORMAT", "atomic_write_bytes", "atomic_write_text", "load_instance",
           "problem_from_dict", "problem_to_dict", "result_to_dict", "save_instance"]


def problem_to_dict(problem: MPCProblem) -> dict[str, Any]:
    """The instance-file dictionary of a paper problem (SPEC §6); other parts are not part of the
    format."""
    if problem.kind not in KINDS or not getattr(problem, "is_paper_problem", False):
        raise InvalidInputError("problem", "only the paper's distance and centroid problems (no extra terms, "
                                           "constraints, models or drift) fit the relaxmpc-instance/1 format")
    data: dict[str, Any] = {
        "format": INSTANCE_FORMAT,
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
    return data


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
    if fmt != INSTANCE_FORMAT:
        raise InvalidInputError("format", f"expected {INSTANCE_FORMAT!r}, got {str(fmt)[:60]!r}")
    kind = _get(data, "kind")
    if not isinstance(kind, str) or kind not in KINDS:
        shown = kind if isinstance(kind, str) else type(kind).__name__
        raise InvalidInputError("kind", f"unknown kind {str(shown)[:40]!r}; available: {', '.join(KINDS)}")
    unknown = set(data) - COMMON_KEYS - KIND_KEYS[kind]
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
    """Read a ``relaxmpc-instance/1`` file; the problem class follows the file's ``kind``.

    Only regular files within the size limit are read (``relaxmpc.limits``), as strict JSON."""
    text = read_text(path, "path")
    return problem_from_dict(parse_json(text, repr(str(path))), require_rigid)


def save_instance(problem: MPCProblem, path: str | os.PathLike) -> None:
    """Write a problem as a ``relaxmpc-instance/1`` file (atomically)."""
    if not isinstance(problem, MPCProblem):
        raise InvalidInputError("problem", f"must be an MPCProblem, got {type(problem).__name__}")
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
