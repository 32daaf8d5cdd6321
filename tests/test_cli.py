"""The command line: JSON outputs and one-line errors with exit code 2."""

import json
import math
import subprocess
import sys

import pytest
from conftest import random_problem

from relaxmpc import save_instance, solve
from relaxmpc.cli import main


def run(*args):
    proc = subprocess.run([sys.executable, "-m", "relaxmpc.cli", *args], capture_output=True, text=True)
    return proc.returncode, proc.stdout, proc.stderr


@pytest.mark.parametrize("strategy", ["distance", "centroid"])
def test_simulate_json_reports_convergence(strategy, capsys, tmp_path):
    assert main(["simulate", "--scenario", "paper", "--strategy", strategy, "--json",
                 "--out", str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("conv_time_s", "energy", "final_error_m", "mean_solve_time_s", "steps"):
        assert key in data
    assert math.isfinite(data["conv_time_s"]) and data["final_error_m"] < 0.05
    assert json.loads((tmp_path / "metrics.json").read_text())["steps"] == 200
    assert (tmp_path / "log.csv").read_text().count("\n") == 202


@pytest.mark.parametrize("kind", ["distance", "centroid"])
def test_solve_prints_a_result_matching_the_api(kind, tmp_path, capsys):
    problem = random_problem(kind, 3)
    path = tmp_path / "p.json"
    save_instance(problem, path)
    assert main(["solve", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["format"] == "relaxmpc-result/1"
    assert data["objective"] == pytest.approx(solve(problem).objective, rel=1e-9)


@pytest.mark.parametrize("content, needle", [
    ("{not json", "not valid JSON"),
    ('{"format": "relaxmpc-instance/1", "kind": "spline"}', "kind"),
    ('{"format": "relaxmpc-instance/1", "kind": "distance"}', "horizon"),
])
def test_bad_instance_gives_exit_2_and_one_line(tmp_path, content, needle):
    path = tmp_path / "bad.json"
    path.write_text(content)
    code, out, err = run("solve", str(path))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err


@pytest.mark.slow
def test_bad_options_give_exit_2():
    for args in (["simulate", "--v-lim", "-1"], ["simulate", "--strategy", "x"], ["frobnicate"],
                 ["solve", "/nonexistent.json"]):
        code, _, err = run(*args)
        assert code == 2 and len(err.strip().splitlines()) == 1, args
