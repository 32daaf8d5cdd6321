"""Every class of malformed instance gives exit 2 and one line from the CLI, and the project's own
exception from the API."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from conftest import random_problem

import relaxmpc as rm
from relaxmpc.instances import problem_from_dict, problem_to_dict
from relaxmpc.modelling.problems import RigidityWarning


def valid(kind="distance"):
    return problem_to_dict(random_problem(kind, 0, prediction_horizon=6, control_horizon=3))


def mutate(path, value, kind="distance"):
    data = valid(kind)
    target = data
    for key in path[:-1]:
        target = target[key]
    if value is KeyError:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return data


NAN, INF = float("nan"), float("inf")
CASES = {
    "nan position": (mutate(["positions", 1], [NAN, 0.0]), "positions"),
    "infinite leader input": (mutate(["leader_inputs", 0], [INF, 0.0]), "leader_inputs"),
    "leader inputs vs Np": (mutate(["leader_inputs"], [[1.0, 0.0]] * 5), "leader_inputs"),
    "previous inputs vs N": (mutate(["previous_inputs"], [[0.0, 0.0]] * 2), "previous_inputs"),
    "distances vs edges": (mutate(["desired_distances"], [1.0, 1.0]), "desired_distances"),
    "initial guess vs Nc": (mutate(["initial_guess"], np.zeros((2, 2, 2)).tolist()), "initial_guess"),
    "zero v_lim": (mutate(["limits", "v_lim"], 0.0), "limits.v_lim"),
    "negative a_lim": (mutate(["limits", "a_lim"], -1.0), "limits.a_lim"),
    "zero sample time": (mutate(["sample_time"], 0), "sample_time"),
    "negative weight": (mutate(["weights", "r"], -0.1), "weights.r"),
    "zero horizon": (mutate(["horizon", "prediction"], 0), "horizon.prediction"),
    "fractional horizon": (mutate(["horizon", "control"], 2.5), "horizon.control"),
    "Nc > Np": (mutate(["horizon", "control"], 9), "horizon.control"),
    "edge out of range": (mutate(["edges", 0], [0, 7]), "edges[0]"),
    "duplicated edge": (mutate(["edges", 1], [1, 0]), "edges[1]"),
    "self-loop": (mutate(["edges", 2], [2, 2]), "edges[2]"),
    "non-positive distance": (mutate(["desired_distances", 0], 0.0), "desired_distances[0]"),
    "triangle inequality": (mutate(["desired_distances"], [1.0, 1.0, 3.0]), "desired_distances"),
    "previous input outside box": (mutate(["previous_inputs", 1], [40.0, 0.0]), "previous_inputs[1]"),
    "unknown kind": (mutate(["kind"], "spline"), "kind"),
    "missing field": (mutate(["positions"], KeyError), "positions"),
    "not numeric": (mutate(["positions"], "here"), "positions"),
    "ragged positions": (mutate(["positions"], [[0, 0], [1], [2, 2]]), "positions"),
    "unknown input set": (mutate(["input_set"], "ball"), "input_set"),
    "bad format": (mutate(["format"], "other/2"), "format"),
    "centroid positions vs N": (mutate(["desired_positions"], [[0, 0]], "centroid"), "desired_positions"),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_api_raises_project_error_naming_the_field(name):
    data, field = CASES[name]
    with pytest.raises(rm.InvalidInputError) as err:
        problem_from_dict(json.loads(json.dumps(data)))
    assert err.value.field.startswith(field), (name, err.value.field)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "relaxmpc.cli", *args], capture_output=True, text=True)


def test_cli_exit_2_one_line_for_every_malformed_class(tmp_path):
    files = []
    for k, name in enumerate(sorted(CASES)):
        path = tmp_path / f"bad{k}.json"
        path.write_text(json.dumps(CASES[name][0]))  # NaN/Infinity as JSON tokens
        files.append((name, path))
    truncated = tmp_path / "truncated.json"
    truncated.write_text(json.dumps(valid())[:120])
    files += [("truncated", truncated), ("missing file", tmp_path / "none.json")]
    # one interpreter for all cases keeps this fast; each call is a separate main()
    script = ("import sys, io, contextlib; from relaxmpc.cli import main\n"
              "for f in sys.argv[1:]:\n"
              "    err = io.StringIO()\n"
              "    with contextlib.redirect_stderr(err): code = main(['solve', f])\n"
              "    print(code, repr(err.getvalue()))\n")
    proc = subprocess.run([sys.executable, "-c", script, *[str(p) for _, p in files]], capture_output=True, text=True)
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == len(files)
    for (name, _), line in zip(files, lines):
        code, err = line.split(" ", 1)
        err = eval(err)  # the repr printed above
        assert code == "2", (name, err)
        assert err.count("\n") == 1 and "Traceback" not in err and err.startswith("relaxmpc: error:"), (name, err)


def test_real_cli_process_for_one_bad_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(CASES["Nc > Np"][0]))
    proc = run_cli("solve", str(path))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "horizon.control" in proc.stderr


def test_non_rigid_graph_warns_or_errors_on_request():
    square = rm.Formation.from_positions([[0, 0], [1, 0], [1, 1], [0, 1]], edges=[(0, 1), (1, 2), (2, 3), (3, 0)])
    data = dict(positions=square.positions, previous_inputs=np.zeros((4, 2)), leader_inputs=np.zeros((20, 2)))
    with pytest.warns(RigidityWarning, match="not infinitesimally rigid"):
        rm.DistanceMPC.from_formation(square, **data)
    with pytest.raises(rm.InvalidInputError, match="rank"):
        rm.DistanceMPC.from_formation(square, require_rigid=True, **data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rm.DistanceMPC.from_formation(rm.Formation.isosceles(), **{**data, "positions": np.zeros((3, 2)),
                                                                   "previous_inputs": np.zeros((3, 2))})


def test_unknown_backend_lists_available():
    with pytest.raises(rm.SolverNotFoundError, match="block-activeset"):
        rm.solve(random_problem("distance", 0), backend="gurobi")


def test_internal_failure_exit_1_with_hint(tmp_path, monkeypatch, capsys):
    from relaxmpc import cli

    def boom(*args, **kwargs):
        raise RuntimeError("solver exploded\nsecond line")

    path = tmp_path / "ok.json"
    path.write_text(json.dumps(valid()))
    monkeypatch.setattr("relaxmpc.solvers.solve", boom)
    assert cli.main(["solve", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--debug" in err
