"""Reading and writing ``relaxmpc-instance/1`` and ``relaxmpc-result/1`` files (SPEC §6)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InvalidInputError
from .problems import CentroidMPC, DistanceMPC, MPCProblem

INSTANCE_FORMAT = "relaxmpc-instance/1"
RESULT_FORMAT = "relaxmpc-result/1"
KINDS = {"distance": DistanceMPC, "centroid": CentroidMPC}


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename, so that a reader
    never sees a partial file and an interrupted write leaves the old file intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def problem_to_dict(problem: MPCProblem) -> dict[str, Any]:
    """The instance-file dictionary of a problem (SPEC §6)."""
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
    else:
        data["desired_positions"] = problem.desired_positions.tolist()
    data.update(
        {
            "horizon": {"prediction": problem.prediction_horizon, "control": problem.control_horizon},
            "sample_time": problem.sample_time,
            "weights": {"q": problem.q, "r": problem.r},
            "limits": {"v_lim": problem.v_lim, "a_lim": problem.a_lim},
            "input_set": problem.input_set,
        }
    )
    if problem.initial_guess is not None:
        data["initial_guess"] = problem.initial_guess.tolist()
    return data


def _get(data: dict, key: str, where: str = "") -> Any:
    if not isinstance(data, dict):
        raise InvalidInputError(where.rstrip(".") or "instance", "must be a JSON object")
    if key not in data:
        raise InvalidInputError(f"{where}{key}", "is missing")
    return data[key]


def problem_from_dict(data: dict[str, Any], require_rigid: bool = False) -> MPCProblem:
    """Build and validate a problem from an instance dictionary (a non-rigid graph warns, or
    raises with ``require_rigid``)."""
    if not isinstance(data, dict):
        raise InvalidInputError("instance", "must be a JSON object")
    fmt = data.get("format", INSTANCE_FORMAT)
    if fmt != INSTANCE_FORMAT:
        raise InvalidInputError("format", f"expected {INSTANCE_FORMAT!r}, got {fmt!r}")
    kind = _get(data, "kind")
    if kind not in KINDS:
        raise InvalidInputError("kind", f"unknown kind {kind!r}; available: {', '.join(KINDS)}")
    horizon = _get(data, "horizon")
    weights = _get(data, "weights")
    limits = _get(data, "limits")
    common = dict(
        positions=_get(data, "positions"),
        previous_inputs=_get(data, "previous_inputs"),
        leader_inputs=_get(data, "leader_inputs"),
        prediction_horizon=_get(horizon, "prediction", "horizon."),
        control_horizon=_get(horizon, "control", "horizon."),
        sample_time=_get(data, "sample_time"),
        q=_get(weights, "q", "weights."),
        r=_get(weights, "r", "weights."),
        v_lim=_get(limits, "v_lim", "limits."),
        a_lim=_get(limits, "a_lim", "limits."),
        input_set=data.get("input_set", "box"),
        initial_guess=data.get("initial_guess"),
    )
    if kind == "distance":
        edges = _get(data, "edges")
        if not isinstance(edges, list) or not all(isinstance(e, list) for e in edges):
            raise InvalidInputError("edges", "must be a list of [i, j] pairs")
        for index, e in enumerate(edges):
            if len(e) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) for v in e):
                raise InvalidInputError(f"edges[{index}]", f"must be a pair of integers, got {e!r}")
        return DistanceMPC(edges=tuple(map(tuple, edges)), desired_distances=_get(data, "desired_distances"),
                           require_rigid=require_rigid, **common)
    return CentroidMPC(desired_positions=_get(data, "desired_positions"), **common)


def load_instance(path: str | os.PathLike, require_rigid: bool = False) -> MPCProblem:
    """Read a ``relaxmpc-instance/1`` file; the problem class follows the file's ``kind``."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise InvalidInputError("path", f"cannot read {str(path)!r}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise InvalidInputError("path", f"{str(path)!r} is not UTF-8 text") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(
            "instance", f"{str(path)!r} is not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
        ) from None
    return problem_from_dict(data, require_rigid)


def save_instance(problem: MPCProblem, path: str | os.PathLike) -> None:
    """Write a problem as a ``relaxmpc-instance/1`` file (atomically)."""
    atomic_write_text(path, json.dumps(problem_to_dict(problem), indent=1) + "\n")


def result_to_dict(result) -> dict[str, Any]:
    """A solve result as a ``relaxmpc-result/1`` dictionary (SPEC §6)."""
    return {
        "format": RESULT_FORMAT,
        "status": result.status,
        "objective": float(result.objective),
        "inputs": np.asarray(result.inputs).tolist(),
        "iterations": int(result.iterations),
        "solve_time_s": float(result.solve_time),
        "method": result.method,
        "solver": result.solver,
        "qp_iterations": int(result.qp_iterations),
        "message": result.message,
    }
