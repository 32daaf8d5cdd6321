"""Hostile input: every malformed file, option or value is answered with exit code 2 and one line
(or a RelaxmpcError from the API) in bounded time and memory; no code runs from data files; a
non-finite or infeasible answer is never "optimal"."""

import json
import math
import os
import subprocess
import sys
import time
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import relaxmpc as rm
from relaxmpc.cli import main
from relaxmpc.instances import problem_to_dict
from relaxmpc.studies.sweep import config_from_dict, load_config


def cli(*args):
    proc = subprocess.run([sys.executable, "-m", "relaxmpc.cli", *args], capture_output=True, text=True, timeout=120)
    return proc.returncode, proc.stdout, proc.stderr


def one_line_error(code, err):
    return code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.fixture(scope="module")
def instance():
    return problem_to_dict(rm.sim.initial_problem(rm.paper_scenario()))


# ---------------------------------------------------------------------------- no silent wrong answers
def test_nan_start_is_refused_and_nan_inputs_are_infinitely_infeasible():
    problem = rm.sim.initial_problem(rm.paper_scenario())
    with pytest.raises(rm.InvalidInputError, match="initial_guess"):
        rm.solve(problem, initial_guess=np.full((4, 2, 2), np.nan))
    assert problem.constraint_violation(np.full((4, 2, 2), np.nan)) == math.inf
    assert math.isnan(problem.objective(np.full((4, 2, 2), np.nan)))


def test_a_method_returning_garbage_is_not_reported_optimal():
    def nan_method(problem, request):
        return rm.SolveResult(status="optimal", objective=0.0, inputs=np.full(problem.input_shape, np.nan),
                              iterations=1, solve_time=0.0)

    def infeasible_method(problem, request):
        return rm.SolveResult.from_inputs(problem, np.full(problem.input_shape, 99.0), status="optimal")

    problem = rm.sim.initial_problem(rm.paper_scenario())
    for name, fn in (("nan-method", nan_method), ("infeasible-method", infeasible_method)):
        rm.register_method(name, fn, replace=True)
        try:
            result = rm.solve(problem, method=name)
            assert result.status == "solver_error"
            assert result.objective == problem.objective(result.inputs) or math.isnan(result.objective)
        finally:
            rm.METHODS.unregister(name)


@pytest.mark.slow
def test_data_whose_objective_overflows_is_refused_and_json_output_is_valid(tmp_path, instance):
    data = dict(instance, positions=[[0, 0], [1e308, 0], [0, 1e308]])
    (tmp_path / "big.json").write_text(json.dumps(data))
    code, _, err = cli("solve", str(tmp_path / "big.json"), "--json")
    assert one_line_error(code, err) and "not finite" in err
    # the simulate metrics of a run that never converges hold inf: printed as JSON null
    code, out, _ = cli("simulate", "--v-lim", "0.5", "--json")
    data = json.loads(out)
    assert code == 0 and data["conv_time_s"] is None and "Infinity" not in out


def test_a_feasible_problem_is_never_reported_infeasible_by_the_qp():
    problem = rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=2000), "centroid")
    result = rm.solve(problem)
    assert result.status == "optimal" and problem.constraint_violation(result.inputs) <= 1e-9


# ---------------------------------------------------------------------------- files and resources
@pytest.mark.slow
def test_special_files_and_huge_files_are_refused_without_reading(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    sparse = tmp_path / "sparse.json"
    with open(sparse, "wb") as fh:
        fh.truncate(2**30)
    for path in (fifo, "/dev/zero", sparse, tmp_path):
        code, _, err = cli("solve", str(path))  # cli() has a timeout: a hang fails the test
        assert one_line_error(code, err), (path, err)


@pytest.mark.parametrize("change, field", [
    ({"kind": ["distance"]}, "kind"), ({"kind": {"a": 1}}, "kind"),
    ({"horizon": {"prediction": "15", "control": 4}}, "horizon.prediction"),
    ({"horizon": {"prediction": True, "control": 4}}, "horizon.prediction"),
    ({"horizon": {"prediction": 100000, "control": 4}}, "horizon.prediction"),
    ({"weights": {"q": "1", "r": 0.05}}, "weights.q"), ({"intial_guess": []}, "intial_guess"),
    ({"positions": [[0, 0]] * 3000}, "positions"),
])
def test_bad_instance_values_name_the_field(tmp_path, instance, change, field):
    path = tmp_path / "i.json"
    path.write_text(json.dumps({**instance, **change}))
    code, _, err = cli("solve", str(path))
    assert one_line_error(code, err) and f"error: {field}" in err, err


@pytest.mark.slow
def test_deeply_nested_and_huge_integer_json_are_exit_2(tmp_path):
    for text in ("[" * 100000 + "]" * 100000, '{"kind": "distance", "sample_time": ' + "9" * 5000 + "}",
                 '{"kind": "distance", "sample_time": NaN}'):
        path = tmp_path / "x.json"
        path.write_text(text)
        code, _, err = cli("solve", str(path))
        assert one_line_error(code, err), err


def test_duplicate_json_keys_are_refused_naming_the_key(tmp_path, instance):
    """A file with a key given twice is ambiguous (json.loads keeps the last one silently)."""
    text = json.dumps(instance)[:-1] + ', "sample_time": 0.1}'
    path = tmp_path / "dup.json"
    path.write_text(text)
    code, _, err = cli("solve", str(path))
    assert one_line_error(code, err) and "duplicate key 'sample_time'" in err, err


def test_resource_estimates_refuse_before_allocating():
    big = rm.Formation.regular_polygon(2000, 1.0, rm.Graph.minimally_rigid(2000).edges)
    with pytest.raises(rm.ResourceLimitError, match="robots exceed"):
        rm.CentroidMPC.from_formation(big, positions=np.zeros((2000, 2)), previous_inputs=np.zeros((2000, 2)),
                                      leader_inputs=np.zeros((20, 2)))
    with rm.limits.limits(max_robots=5000):
        problem = rm.CentroidMPC.from_formation(big, positions=np.zeros((2000, 2)),
                                                previous_inputs=np.zeros((2000, 2)), leader_inputs=np.zeros((20, 2)))
        started = time.process_time()
        with pytest.raises(rm.ResourceLimitError, match="'qp' needs an estimated .* GiB"):
            rm.solve(problem)  # memory is checked per method, from the terms' counts: nothing large is built
        assert time.process_time() - started < 10.0  # CPU seconds (about 0.5 s); the program alone takes 37 s
    from relaxmpc.paper import paper_problem

    small = paper_problem()
    assert rm.solve(small, method="scp-local").status == "optimal"  # its estimate is kept ...
    with rm.limits.limits(max_memory_gb=0.01), pytest.raises(rm.ResourceLimitError, match="GiB"):
        rm.solve(small, method="scp-local")  # ... and judged against the limit of the moment
    assert rm.solve(small, method="scp-local").status == "optimal"
    with pytest.raises(rm.ResourceLimitError, match="Np"):
        rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=10**6))
    with pytest.raises(rm.ResourceLimitError):
        rm.paper_scenario(duration=1e12)


def test_large_and_collinear_formations_are_checked_fast_and_correctly():
    started = time.process_time()
    f = rm.Formation.regular_polygon(2000, 1.0, rm.Graph.minimally_rigid(2000).edges)
    assert rm.Formation(f.graph, f.distances).check_realizable().ok
    assert time.process_time() - started < 10.0  # CPU seconds: the triangle test is linear in the edges
    collinear = rm.Formation(rm.Graph.complete(3), np.array([1.0, 1.0, 2.0]))
    assert collinear.check_realizable().ok
    with pytest.raises(rm.InvalidInputError, match="degenerate"):
        rm.DistanceMPC(edges=collinear.graph.edges, desired_distances=collinear.distances, require_rigid=True,
                       positions=np.array([[0, 0], [1, 1], [2, 2.0]]), previous_inputs=np.zeros((3, 2)),
                       leader_inputs=np.zeros((20, 2)))


def test_time_limit_stops_every_iterative_method():
    problem = rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=400, control_horizon=40))
    for method in ("scp", "slsqp"):
        started = time.process_time()
        result = rm.solve(problem, method=method, time_limit=0.05)
        assert time.process_time() - started < 5.0, method  # CPU seconds, 100x the limit
        assert result.status == "time_limit", (method, result.status)
    # IPOPT's limit covers the solve once its NLP is built
    small = rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=60, control_horizon=12))
    rm.solve(small, method="ipopt", time_limit=1e-4)
    started = time.process_time()
    assert rm.solve(small, method="ipopt", time_limit=1e-4).status == "time_limit"
    assert time.process_time() - started < 5.0


def test_the_compiled_scp_loop_keeps_a_time_limit():
    """A time limit does not send SCP to the Python loop: a limit it does not reach gives the
    untimed iterates, all compiled; one already past stops before the first iteration."""
    problem = rm.sim.initial_problem(rm.paper_scenario())
    free = rm.solve(problem, method="scp-local")
    timed = rm.solve(problem, method="scp-local", time_limit=3600.0)
    assert timed.status == free.status == "optimal"
    assert timed.stats["compiled_iterations"] == timed.iterations == free.iterations > 0
    assert [h["objective"] for h in timed.history] == [h["objective"] for h in free.history]
    past = rm.solve(problem, method="scp-local", time_limit=1e-9)
    assert past.status == "time_limit" and past.iterations == 0
    assert np.array_equal(past.inputs, problem.default_guess())  # the start, unchanged
    assert past.objective == pytest.approx(problem.objective(past.inputs))


@pytest.mark.slow
def test_ipopt_time_limit_covers_the_nlp_build():
    pytest.importorskip("casadi")
    from relaxmpc.solvers import nlp

    problem = rm.sim.initial_problem(rm.paper_scenario(prediction_horizon=160, control_horizon=32))
    result = rm.solve(problem, method="ipopt", time_limit=1e-3)
    building = bool(nlp._PENDING)  # the build was still running when the answer came back
    assert result.status == "time_limit" and "building the NLP" in result.message
    assert result.objective == pytest.approx(problem.objective(result.inputs))
    assert building
    nlp._finish_pending()
    # the build finished in the background and is used by the next call
    assert rm.solve(problem, method="ipopt", time_limit=600.0).status == "optimal"


@pytest.mark.parametrize("method", ["fatrop", "scp-relaxed", "qp"])
def test_methods_without_a_time_limit_refuse_one_by_name(method):
    problem = rm.sim.initial_problem(rm.paper_scenario())
    if method == "qp":
        problem = rm.CentroidMPC.from_formation(rm.paper_scenario().formation, positions=problem.positions,
                                                previous_inputs=problem.previous_inputs,
                                                leader_inputs=problem.leader_inputs)
    with pytest.raises(rm.InvalidInputError, match="time_limit.*cannot honour a time limit"):
        rm.solve(problem, method=method, time_limit=1.0)


@pytest.mark.parametrize("options", [
    {"max_iterations": "5"}, {"starts": None}, {"tol_step": -1}, {"initial_radius": float("nan")},
    {"time_limit": 0}, {"model": "quasi"}, {"penalty": float("inf")}, {"seed": 1.5},
])
def test_bad_settings_are_project_errors(options):
    problem = rm.sim.initial_problem(rm.paper_scenario())
    with pytest.raises(rm.InvalidInputError):
        rm.solve(problem, **options)


@pytest.mark.parametrize("call", [
    lambda: rm.DistanceMPC.from_formation(None, positions=np.zeros((3, 2))),
    lambda: rm.solve("not a problem"),
    lambda: rm.solve(rm.sim.initial_problem(rm.paper_scenario()), method=3.5),
    lambda: rm.Formation.from_positions("abc"),
    lambda: rm.paper_scenario(duration="long"),
    lambda: rm.paper_scenario(initial_positions=[[0, 0]]),
    lambda: rm.sim.SinePath(speed=-1),
    lambda: rm.InputLimits(upper=(1.0,), rate=(0.0,)),
    lambda: rm.BearingTracking(edges=((0, 1),)),
    lambda: rm.sim.LossyChannel(loss_probability=2.0),
])
def test_api_misuse_raises_relaxmpc_errors(call):
    with pytest.raises(rm.RelaxmpcError):
        call()


def test_written_files_follow_the_umask(tmp_path):
    from relaxmpc.io import atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
        assert (os.stat(tmp_path / "a.txt").st_mode & 0o777) in (0o644, 0o666 & ~0o022)
    finally:
        os.umask(old)


def test_long_rigidity_messages_stay_one_short_line():
    f = rm.Formation.regular_polygon(60, 1.0, rm.Graph.minimally_rigid(60).edges[:-1])
    message = f.check_rigid().message
    assert len(message) < 200 and "(0, 1)" not in message


# ---------------------------------------------------------------------------- no code from data
@pytest.mark.slow
def test_the_reproduce_cache_is_data_only(tmp_path):
    from relaxmpc import runs

    run = runs.Run(rm.paper_scenario(duration=0.2), "centroid", keep_log=True)
    runs.run_all([run], workers=1, progress=False, cache=tmp_path)
    files = sorted(p.suffix for p in tmp_path.iterdir())
    assert files == [".json", ".npz"]
    key = runs.run_key(run)
    # a planted pickle next to it is never read; a tampered entry is recomputed, not trusted
    import pickle

    (tmp_path / f"{key}.pkl").write_bytes(pickle.dumps(os.system))
    meta = json.loads((tmp_path / f"{key}.json").read_text())
    meta["key"] = "someone else's"
    (tmp_path / f"{key}.json").write_text(json.dumps(meta))
    calls = []
    real = runs.execute
    try:
        runs.execute = lambda r: calls.append(r) or real(r)
        again = runs.run_all([run], workers=1, progress=False, cache=tmp_path)
    finally:
        runs.execute = real
    assert len(calls) == 1 and again[0][1].positions.shape == (5, 3, 2)


# ---------------------------------------------------------------------------- property-based
JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-10**30, 10**30) |
                           st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=5),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                                       max_size=3), max_leaves=12)
KEYS = ["kind", "positions", "previous_inputs", "leader_inputs", "edges", "desired_distances", "horizon",
        "sample_time", "weights", "limits", "input_set", "initial_guess", "format"]


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(key=st.sampled_from(KEYS), value=JSON_VALUES, drop=st.booleans())
def test_any_mutated_instance_is_solved_or_answered_with_exit_2(tmp_path, instance, capsys, key, value, drop):
    data = dict(instance)
    if drop:
        data.pop(key, None)
    else:
        data[key] = value
    path = tmp_path / "m.json"
    path.write_text(json.dumps(data))
    tracemalloc.start()
    started = time.process_time()
    code = main(["solve", str(path)])
    elapsed = time.process_time() - started
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    err = capsys.readouterr().err
    assert code in (0, 2), err
    if code == 2:
        assert len(err.strip().splitlines()) == 1
    assert elapsed < 20 and peak < 500 * 2**20


TOML_VALUES = st.one_of(st.integers(-5, 10**9), st.floats(allow_nan=True), st.text(max_size=6), st.booleans(),
                        st.lists(st.one_of(st.integers(-3, 300), st.floats(-10, 10), st.text(max_size=4)),
                                 min_size=0, max_size=3), st.dictionaries(st.text(max_size=5), st.integers(),
                                                                          max_size=2))
CONFIG_KEYS = ["name", "seed", "repetitions", "duration", "random", "plugins", "scenario", "repetitons"]
GRID_KEYS = ["n_robots", "v_lim", "a_lim", "strategy", "method", "backend", "graph", "speed"]


@settings(max_examples=120, deadline=None)
@given(top=st.dictionaries(st.sampled_from(CONFIG_KEYS), TOML_VALUES, max_size=3),
       grid=st.dictionaries(st.sampled_from(GRID_KEYS), TOML_VALUES, max_size=3))
def test_any_sweep_config_is_accepted_or_names_the_key(top, grid):
    data = {**top, "grid": grid}
    try:
        config = config_from_dict(data)
    except rm.RelaxmpcError as exc:
        assert str(exc)
    else:
        assert config.n_cases <= rm.limits.LIMITS.max_sweep_cases


@pytest.mark.slow
def test_bad_sweep_files_are_exit_2(tmp_path):
    for text in ('duration = "long"\n[grid]\nn_robots = [3]\n', 'random = 5\n[grid]\nn_robots = [3]\n',
                 "duration = 1e-9\n[grid]\nn_robots = [3]\n", "duration = 1e12\n[grid]\nn_robots = [3]\n",
                 "repetitons = 3\n[grid]\nn_robots = [3]\n", "[grid]\nn_robots = [3.7]\n",
                 "[grid]\na_lim = [0.0]\n", '[grid]\nmethod = ["scpp"]\n',
                 "repetitions = 10000000\n[grid]\nv_lim=[1.0]\n"):
        path = tmp_path / "c.toml"
        path.write_text(text)
        code, _, err = cli("sweep", str(path), "--out", str(tmp_path / "out"))
        assert one_line_error(code, err), (text, err)
    (tmp_path / "b.toml").write_bytes(bytes(range(256)))
    assert one_line_error(*cli("sweep", str(tmp_path / "b.toml"), "--out", str(tmp_path / "o"))[::2])
    with pytest.raises(rm.InvalidInputError):
        load_config(tmp_path / "b.toml")
