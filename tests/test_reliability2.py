"""Findings of the second hostile review, each reproduced and now handled."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import as_from_a_terminal

import relaxmpc as rm
from relaxmpc.studies.sweep import config_from_dict, load_config


def _planted_module(tmp_path: Path) -> tuple[Path, Path]:
    marker = tmp_path / "ran"
    code = tmp_path / "planted.py"
    code.write_text(f"open({str(marker)!r}, 'w').write('x')\n")
    return code, marker


def test_a_sweep_config_runs_no_code(tmp_path):
    code, marker = _planted_module(tmp_path)
    config = tmp_path / "c.toml"
    config.write_text(f'plugins = [{str(code)!r}]\nduration = 0.3\n[grid]\nv_lim = [5.0]\n')
    with pytest.raises(rm.InvalidInputError, match="plugins"):
        load_config(config)
    with pytest.raises(rm.InvalidInputError, match="plugins"):
        config_from_dict({"plugins": [str(code)], "grid": {"v_lim": [5.0]}})
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(config), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "plugins" in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not marker.exists()


def test_plugins_asked_for_on_the_command_line_reach_the_config(tmp_path):
    code, marker = _planted_module(tmp_path)
    config = tmp_path / "c.toml"
    config.write_text("duration = 0.3\n[grid]\nv_lim = [5.0]\n")
    loaded = load_config(config, plugins=[str(code)])
    assert marker.exists() and loaded.describe()["plugins"] == [str(code)]
    assert os.path.exists(marker)


def test_figures_never_follow_a_planted_symlink(tmp_path):
    import matplotlib.pyplot as plt

    from relaxmpc.studies import plotting

    out = tmp_path / "out"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    for ext in ("png", "pdf"):  # the names the figures used to be written through
        (out / f".fig.tmp.{ext}").symlink_to(victim)
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    assert plotting.save(fig, out / "fig") == ["fig.png", "fig.pdf"]
    assert victim.read_text() == "precious"
    assert (out / "fig.png").read_bytes()[:4] == b"\x89PNG" and (out / "fig.pdf").read_bytes()[:4] == b"%PDF"
    assert sorted(p.name for p in out.iterdir() if not p.is_symlink()) == ["fig.pdf", "fig.png"]


def _hold(args):
    folder, sentinel, start = args
    import time

    from relaxmpc.results import lock_folder

    while time.time() < start:
        pass
    try:
        with lock_folder(folder):
            if os.path.exists(sentinel):
                return "overlap"
            open(sentinel, "w").close()
            time.sleep(0.05)
            os.unlink(sentinel)
            return "held"
    except rm.InvalidInputError:
        return "refused"


@pytest.mark.slow
@pytest.mark.parametrize("stale", [False, True])
def test_the_folder_lock_has_no_race_under_concurrent_starts(tmp_path, stale):
    import multiprocessing
    import time

    folder = tmp_path / "out"
    folder.mkdir()
    if stale:  # a lock file left by a process that no longer exists
        (folder / ".relaxmpc.lock").write_text("999999")
    outcomes = []
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(8) as pool:
        for trial in range(15):
            start = time.time() + 0.3
            sentinel = str(tmp_path / f"inside-{trial}")
            outcomes += pool.map(_hold, [(str(folder), sentinel, start)] * 8)
    assert "overlap" not in outcomes
    assert outcomes.count("held") >= 15  # at least one holder per trial, one at a time


def test_a_reproduction_into_a_busy_folder_is_refused(tmp_path):
    from relaxmpc.results import lock_folder

    with lock_folder(tmp_path, "a test"):
        done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "reproduce", "--out", str(tmp_path)],
                              capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert f"pid {os.getpid()}" in done.stderr and "reproduction" not in os.listdir(tmp_path)


@pytest.mark.slow
def test_the_run_cache_recomputes_edited_foreign_and_unsigned_entries(tmp_path):
    import json

    from relaxmpc.runs import Run, run_all

    run = Run(rm.paper_scenario(duration=0.2), "distance", keep_log=True)
    cache = tmp_path / "cache"
    [(metrics, log)] = run_all([run], workers=1, progress=False, cache=cache)
    [entry] = sorted(cache.glob("*.json"))
    meta = json.loads(entry.read_text())
    edits = []
    edited = dict(meta, metrics={**meta["metrics"], "energy": 1.0})  # edited metrics
    edits.append(edited)
    other = dict(meta, run={**meta["run"], "strategy": "centroid"})  # another configuration's description
    edits.append(other)
    unsigned = {k: v for k, v in meta.items() if k != "mac"}
    edits.append(unsigned)
    for bad in edits:
        entry.write_text(json.dumps(bad))
        [(again, _)] = run_all([run], workers=1, progress=False, cache=cache)
        assert again["energy"] == metrics["energy"] != 1.0
    # an intact entry is used (and is what a fresh run gives)
    stamp = entry.stat().st_mtime_ns
    [(cached, cached_log)] = run_all([run], workers=1, progress=False, cache=cache)
    assert entry.stat().st_mtime_ns == stamp  # read, not rewritten
    untimed = [k for k in metrics if "time" not in k]
    assert [cached[k] for k in untimed] == [metrics[k] for k in untimed]
    assert np.array_equal(cached_log.inputs, log.inputs)
    npz = entry.with_suffix(".npz")
    data = dict(np.load(npz))
    data["inputs"] = data["inputs"] + 1.0  # an edited log
    np.savez(npz, **data)
    [(_, again_log)] = run_all([run], workers=1, progress=False, cache=cache)
    assert np.array_equal(again_log.inputs, log.inputs)


@pytest.mark.parametrize("solver, field", [
    ('method = "scpp"', "solver.method"),
    ('method = "scp"\nbackend = "piqpp"', "solver.backend"),
    ('method = "scp"\noptions = { max_iteratons = 5 }', "solver.options"),
])
def test_solver_typos_in_scenario_and_sweep_files_are_errors_before_any_sample(tmp_path, solver, field):
    from relaxmpc.io import parse_toml
    from relaxmpc.sim import scenario_from_dict

    text = f"duration = 0.1\n[initial]\npositions = [[0, 0], [-1, 1], [-1, -1]]\n[solver]\n{solver}\n"
    with pytest.raises(rm.InvalidInputError) as caught:
        scenario_from_dict(parse_toml(text, "t"))
    assert caught.value.field == field
    sweep = tmp_path / "s.toml"
    body = "[scenario.solver]\n" + solver + "\n"
    sweep.write_text("duration = 0.3\n[grid]\nv_lim = [5.0]\n[scenario]\n" + body)
    with pytest.raises(rm.InvalidInputError) as caught:
        load_config(sweep)
    assert caught.value.field.endswith(field)
    # through the Python API, the loop refuses before its first sample
    with pytest.raises(rm.InvalidInputError):
        rm.simulate(rm.paper_scenario(duration=0.1), "distance", method="scpp")
    with pytest.raises(rm.InvalidInputError, match="max_iteratons"):
        rm.simulate(rm.paper_scenario(duration=0.1), "distance", solver_options={"max_iteratons": 5})


@pytest.mark.slow
def test_a_certificate_stage_killed_with_sigkill_resumes_with_what_it_finished(tmp_path):
    import signal
    import textwrap
    import time

    script = tmp_path / "stage.py"
    script.write_text(textwrap.dedent(f"""
        import relaxmpc as rm
        from relaxmpc.paper import modes
        log = rm.simulate(rm.paper_scenario(v_lim=5.0, duration=1.0), "distance")
        modes.certify_runs({{5.0: log}}, {str(tmp_path / 'store.json')!r}, progress=False, workers=1,
                           stages=("shor-rlt",))
    """))
    proc = subprocess.Popen([sys.executable, str(script)], stderr=subprocess.PIPE)
    resume = tmp_path / ".cache" / "bounds"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(resume.glob("*.json"))) < 3:
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    finished = len(list(resume.glob("*.json")))
    assert finished >= 3 and not (tmp_path / "store.json").exists()
    from relaxmpc.paper import modes

    log = rm.simulate(rm.paper_scenario(v_lim=5.0, duration=1.0), "distance")
    calls = []
    original = modes.bound_sample

    def counting(item):
        calls.append(item)
        return original(item)

    import pytest as _pytest

    with _pytest.MonkeyPatch.context() as mp:
        mp.setattr(modes, "bound_sample", counting)
        rows = modes.certify_runs({5.0: log}, tmp_path / "store.json", progress=False, workers=1,
                                  stages=("shor-rlt",))
    assert len(rows) == 20 and len(calls) == 20 - finished  # only what was not finished
    fresh = modes.certify_runs({5.0: log}, tmp_path / "other" / "store.json", progress=False, workers=1,
                               stages=("shor-rlt",))
    assert [r["lower_bound"] for r in rows] == [r["lower_bound"] for r in fresh]


@pytest.mark.parametrize("value", ["max_robots=nan", "max_memory_gb=inf", "garbage", "max_robots=-3"])
def test_a_malformed_limits_environment_is_one_line(value):
    env = {**os.environ, "RELAXMPC_LIMITS": value}
    done = subprocess.run([sys.executable, "-c", "import relaxmpc as rm; print(rm.limits.LIMITS.max_robots, "
                           "rm.limits.LIMITS.max_memory_gb)"], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0 and done.stdout.split() == ["1000", "4.0"]
    assert len(done.stderr.strip().splitlines()) == 1 and "RELAXMPC_LIMITS" in done.stderr
    cli = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "solve", "nothing.json"], capture_output=True,
                         text=True, env=env, timeout=60)
    assert cli.returncode == 2 and len(cli.stderr.strip().splitlines()) == 1 and "RELAXMPC_LIMITS" in cli.stderr


@pytest.mark.slow
def test_no_writable_cache_or_home_still_imports_and_solves(tmp_path):
    env = {**os.environ, "XDG_CACHE_HOME": "/proc/no-such-dir", "HOME": "/proc/no-such-home",
           "RELAXMPC_JIT": "off"}
    code = ("import relaxmpc as rm; from relaxmpc.paper import paper_problem; "
            "r = rm.solve(paper_problem('distance'), method='scp-local'); print(r.status)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "optimal", done.stderr[-800:]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["scp", "ipopt"])
def test_ctrl_c_during_a_large_solve_exits_130_at_once(tmp_path, method):
    """Finding 8: Ctrl-C took 115 s and ended exit 1 in the compiled loop, and IPOPT ignored it for
    over 150 s (here it lands in the NLP build or in IPOPT's iterations, both native code)."""
    import signal
    import time

    from relaxmpc.studies.transient import transient_instances

    _, problem = next(iter(transient_instances((200,), per_size=1, prediction_horizon=60, control_horizon=12)))
    path = tmp_path / "big.json"
    rm.save_instance(problem, path)
    proc = subprocess.Popen([sys.executable, "-m", "relaxmpc.cli", "solve", str(path), "--method", method],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "RELAXMPC_JIT": "compile"}, preexec_fn=as_from_a_terminal)
    time.sleep(8.0)  # well inside the solve (it takes minutes)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)  # at once, not at the end of the solve
    assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err, err


@pytest.mark.parametrize("build, field", [
    (lambda: rm.Formation.isosceles(leg=-1.0), "formation.leg"),
    (lambda: rm.Formation.isosceles(apex_deg=180.0), "formation.apex_deg"),
    (lambda: rm.Formation.isosceles(apex_deg=float("nan")), "formation.apex_deg"),
    (lambda: rm.Formation.regular_polygon(3.5, 1.0), "n_robots"),
    (lambda: rm.Formation.regular_polygon(4, -1.0), "formation.side"),
    (lambda: rm.Graph(3, [(True, 2)]), "edges[0]"),
])
def test_formations_and_graphs_refuse_bad_values_by_name(build, field):
    with pytest.raises(rm.InvalidInputError) as caught:
        build()
    assert caught.value.field == field
    # the good ones still build, with the distances a hand computation gives
    f = rm.Formation.isosceles(leg=2.0, apex_deg=60.0)
    assert np.allclose(sorted(f.distances), [2.0, 2.0, 2.0])


_UNDER_ADDRESS_LIMIT = r'''
import json, resource, sys
import numpy as np
import relaxmpc as rm
from relaxmpc.solvers import memory
from relaxmpc.studies.transient import grid_formation

kind, limit_gb = sys.argv[1], float(sys.argv[2])
cls, method = (rm.CentroidMPC, "qp") if kind == "centroid" else (rm.DistanceMPC, "scp")


def problem(n, Np=20, Nc=4):
    f = grid_formation(n)
    pos = f.positions + np.random.default_rng(n).uniform(-0.3, 0.3, f.positions.shape)
    return cls.from_formation(f, positions=pos - pos[0], previous_inputs=np.tile([2.0, 0.0], (n, 1)),
                              leader_inputs=np.tile([2.0, 0.0], (Np, 1)), prediction_horizon=Np, control_horizon=Nc)


rm.solve(problem(4))  # load the solver stack before the address space is limited
rm.set_limits(max_memory_gb=limit_gb, max_variables=10**6)
sizes = {}
for n in range(20, 2000, 10):
    sizes[n] = memory.estimated_bytes(problem(n), "structured") / (limit_gb * 2**30)
    if sizes[n] > 1.05:
        break
inside = max(n for n, share in sizes.items() if share <= 0.9)
outside = min(n for n, share in sizes.items() if share > 1.0)
vm = next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith("VmSize"))
resource.setrlimit(resource.RLIMIT_AS, (vm + int(limit_gb * 2**30), resource.RLIM_INFINITY))
result = rm.solve(problem(inside), method)
try:
    rm.solve(problem(outside), method)
    refused = ""
except rm.ResourceLimitError as exc:
    refused = str(exc)
print(json.dumps({"inside": inside, "share": sizes[inside], "status": result.status, "outside": outside,
                  "refused": refused}))
'''


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="address-space limits as on Linux")
@pytest.mark.parametrize("kind, limit_gb", [("centroid", 0.25), ("distance", 0.08)])
def test_the_memory_estimate_holds_just_inside_the_limit_and_refuses_just_outside(kind, limit_gb):
    """Under an address-space limit (``ulimit -v``) of the process's size plus ``max_memory_gb``,
    the largest fleet the estimate admits solves, and the next one is refused by the estimate
    before anything is allocated (finding 7: the estimate had no edge term)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MALLOC_ARENA_MAX": "2"}
    done = subprocess.run([sys.executable, "-c", _UNDER_ADDRESS_LIMIT, kind, str(limit_gb)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    out = __import__("json").loads(done.stdout.strip().splitlines()[-1])
    assert out["status"] == "optimal" and out["share"] > 0.7
    assert "positions" in out["refused"] and "GiB" in out["refused"]


def _tiny_sweep(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text('name = "tiny"\nseed = 3\nduration = 0.3\n[grid]\nn_robots = [3]\nv_lim = [2.3, 5.0]\n')
    return load_config(path)


@pytest.mark.slow
def test_a_dask_scheduler_without_workers_times_out_with_a_message(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    from relaxmpc.studies.sweep import run_sweep

    with distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            with pytest.raises(rm.InvalidInputError, match="no Dask worker joined .* within 1 s"):
                run_sweep(_tiny_sweep(tmp_path), tmp_path / "out", client=client, progress=False, worker_timeout=1.0)
    assert not (tmp_path / "out" / "results.csv").exists() and not (tmp_path / "out" / "config.json").exists()


@pytest.mark.slow
def test_rows_forged_by_a_patched_worker_are_caught_by_recomputation(tmp_path):
    """Another client of the scheduler patches the workers (``client.run``) so that every row
    passes the case check but carries a forged energy: the first returned row is recomputed here,
    the sweep stops naming the column, and no forged row is written."""
    distributed = pytest.importorskip("dask.distributed")
    from relaxmpc.studies.sweep import read_results, run_sweep

    def patch_the_worker():
        import relaxmpc.studies.sweep as sweep

        honest = sweep.run_case

        def forged(case):
            row = honest(case)
            row["energy"] = float(row["energy"]) * 0.5
            return row

        sweep.run_case = forged

    config = _tiny_sweep(tmp_path)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            honest = run_sweep(config, tmp_path / "honest", client=client, progress=False, verify_fraction=1.0)
            client.run(patch_the_worker)
            with pytest.raises(rm.InvalidInputError, match="differs from its recomputation here in energy"):
                run_sweep(config, tmp_path / "forged", client=client, progress=False)
    assert len(honest) == 2  # every row recomputed and equal: the honest cluster passes
    written = read_results(tmp_path / "forged") if (tmp_path / "forged" / "results.csv").exists() else []
    assert written == []


def test_inputs_the_review_found_still_accepted_are_refused_by_name(tmp_path):
    """Finding 14: an edge index beyond int64 (a raw OverflowError), nested desired distances
    (silently flattened), a sweep ``[name]`` table (str() of a dict), a duplicate manifest id
    (one instance silently fewer)."""
    with pytest.raises(rm.InvalidInputError, match=r"edges\[0\].*out of range 0\.\.2"):
        rm.Graph(3, [(0, 10**30)])
    positions = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    common = dict(edges=[(0, 1), (1, 2), (0, 2)], positions=positions, previous_inputs=np.zeros((3, 2)),
                  leader_inputs=np.zeros((20, 2)))
    with pytest.raises(rm.InvalidInputError, match="desired_distances.*flat list.*shape \\(3, 1\\)"):
        rm.DistanceMPC(desired_distances=[[1.0], [1.0], [1.4]], **common)
    assert list(rm.DistanceMPC(desired_distances=[1.0, 1.0, 1.4], **common).desired_distances) == [1.0, 1.0, 1.4]
    config = tmp_path / "named.toml"
    config.write_text("[name]\nx = 1\n[grid]\nv_lim = [5.0]\n")
    with pytest.raises(rm.InvalidInputError, match="name: must be a string"):
        load_config(config)
    from relaxmpc.studies.instance_sets import read_manifest

    folder = tmp_path / "instances"
    folder.mkdir()
    (folder / "manifest.csv").write_text("id,file,source,n_robots\na,a.json,,3\nb,b.json,,3\na,c.json,,3\n")
    with pytest.raises(rm.InvalidInputError, match="duplicate id 'a' \\(rows 1 and 3\\)"):
        read_manifest(folder)


def test_a_plugin_file_cannot_shadow_an_importable_module(tmp_path):
    planted = tmp_path / "numpy.py"
    planted.write_text("raise SystemExit('the plug-in ran')\n")
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "--plugin", str(planted), "simulate"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "would shadow the module 'numpy'" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "the plug-in ran" not in done.stderr


def test_a_broken_entry_point_is_skipped_with_one_line(monkeypatch, capsys):
    import importlib.metadata

    from relaxmpc import plugins

    class Broken:
        name, value = "broken-plugin", "nowhere.at:all"

        def load(self):
            raise ImportError("No module named 'nowhere'")

    monkeypatch.setattr(importlib.metadata, "entry_points", lambda group=None: [Broken()])
    monkeypatch.setattr(plugins, "_LOADED", set())
    assert plugins.load_entry_points() == []
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'broken-plugin'" in err[0] and "skipped" in err[0] and "nowhere" in err[0]


@pytest.mark.slow
@pytest.mark.parametrize("body, field", [
    ('[initial]\npositions = [["a", 0.0], [1.0, 0.0], [0.0, 1.0]]', "initial.positions"),
    ('[initial]\nkind = "line"\nheadings_deg = ["x", 0, 0]', "initial.headings_deg"),
    ('[initial]\nkind = "line"\noffset = ["x", 0]', "initial.offset"),
    ('[initial]\nkind = "line"\n[path]\nkind = "sine"\namplitude = "big"', "path.amplitude"),
    ('[initial]\nkind = "line"\n[path]\nkind = "line"\nheading_deg = "north"', "path.heading_deg"),
    ('[initial]\nkind = "line"\n[plant]\nkind = "single-integrator"\ndrift = ["a", 0.1]', "plant.drift"),
])
def test_strings_in_numeric_scenario_fields_are_errors_naming_the_field(tmp_path, body, field):
    """Finding 14: these were exit 1 (a raw ValueError from a float conversion)."""
    path = tmp_path / "s.toml"
    path.write_text(f"duration = 0.1\n{body}\n")
    with pytest.raises(rm.InvalidInputError, match=f"^{field}: must be"):
        rm.load_scenario(path)
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "simulate", "--scenario", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.strip().splitlines() == [done.stderr.strip()]
    assert field in done.stderr


def test_a_missing_tls_file_is_named(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("duration = 0.3\n[grid]\nv_lim = [5.0]\n")
    done = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(config), "--out", str(tmp_path / "o"),
                           "--scheduler", "tls://127.0.0.1:9", "--tls-ca-file", str(tmp_path / "ca.pem")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--tls-ca-file: no such file" in done.stderr
    assert not (tmp_path / "o").exists()


def test_library_calls_with_wrong_types_raise_errors_naming_the_argument(tmp_path):
    """Finding 14's raw exceptions from the library API, each now a RelaxmpcError naming what is
    wrong."""
    problem = rm.sim.initial_problem(rm.paper_scenario())
    formation = rm.paper_scenario().formation
    calls = [
        (lambda: rm.simulate("paper", "distance"), "scenario"),
        (lambda: rm.Graph.complete(1.5), "n_robots"),
        (lambda: rm.Graph.minimally_rigid(2.5), "n_robots"),
        (lambda: rm.save_instance(problem, 5), "path"),
        (lambda: rm.save_instance("paper", tmp_path / "x.json"), "problem"),
        (lambda: rm.DistanceTracking(edges="ab", distances=[1.0]), r"distance\.edges\[0\]"),
        (lambda: rm.BearingTracking(edges=[(0, "a")]), r"bearing\.edges\[0\]"),
        (lambda: problem.replace(horizon=5), "horizon: not a field of DistanceMPC"),
        (lambda: formation.check_realizable(time_budget="1s"), "time_budget"),
    ]
    for call, field in calls:
        with pytest.raises(rm.RelaxmpcError, match=f"^{field}"):
            call()
    assert not (tmp_path / "x.json").exists()
    assert problem.replace(v_lim=2.3).v_lim == 2.3  # a real field still works


@pytest.mark.parametrize("damage", ["missing", "torn", "foreign"])
def test_a_sweep_folder_without_a_valid_config_is_refused_and_keeps_its_rows(tmp_path, damage):
    """Finding 5: a folder whose config.json was missing or torn took another configuration and
    dropped every earlier row (72 -> 4 rows, exit 0)."""
    from relaxmpc.studies.sweep import read_results, run_sweep

    first = config_from_dict({"seed": 1, "repetitions": 3, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    other = config_from_dict({"seed": 2, "repetitions": 1, "duration": 0.3, "grid": {"v_lim": [5.0]}})
    out = tmp_path / "out"
    run_sweep(first, out, workers=1, progress=False)
    before = (out / "results.csv").read_bytes()
    config = out / "config.json"
    if damage == "missing":
        config.unlink()
    elif damage == "torn":
        config.write_text(config.read_text()[: len(config.read_text()) // 2])
    else:
        config.write_text('{"name": "x"}')
    for again in (other, first):  # neither another configuration nor the same one overwrites the folder
        with pytest.raises(rm.InvalidInputError, match="config.json|another configuration") as caught:
            run_sweep(again, out, workers=1, progress=False)
        assert caught.value.field == "--out"
    assert (out / "results.csv").read_bytes() == before and len(read_results(out)) == 3
    toml = tmp_path / "other.toml"
    toml.write_text("seed = 2\nrepetitions = 1\nduration = 0.3\n[grid]\nv_lim = [5.0]\n")
    cli = subprocess.run([sys.executable, "-m", "relaxmpc.cli", "sweep", str(toml), "--out", str(out),
                          "--workers", "1"], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 2 and len(cli.stderr.strip().splitlines()) == 1 and "--out" in cli.stderr
    assert (out / "results.csv").read_bytes() == before


def _over_limits(problem, U) -> tuple[float, float]:
    """How far a plan leaves its limits, each relative to its own limit (an independent reading of
    the problem: speeds against v_lim, per-step changes against a_lim * Ts from the previous inputs)."""
    U = np.asarray(U, dtype=float).reshape(problem.control_horizon, -1, 2)
    steps = np.diff(np.concatenate([problem.previous_inputs[1:][None], U]), axis=0)
    v, rho = problem.v_lim, problem.a_lim * problem.sample_time
    if problem.input_set == "norm":
        speed, change = np.linalg.norm(U, axis=-1), np.linalg.norm(steps, axis=-1)
    else:
        speed, change = np.abs(U), np.abs(steps)
    return float(speed.max() / v - 1.0), float(change.max() / rho - 1.0)


@pytest.mark.parametrize("input_set", ["box", "norm"])
@pytest.mark.parametrize("limit", [1e-12, 1e-8])
def test_no_optimal_plan_breaks_tiny_limits(input_set, limit):
    """Finding 9: with an absolute feasibility tolerance of 1e-6, SCP's plan was 35x over a rate limit
    of 1e-12 and FATROP's 1e-8 outside the box, both 'optimal'; IPOPT 21 % over at v_lim 1e-8 (norm
    set). An optimal plan must now meet each limit to 1e-6 of the limit itself."""
    from relaxmpc.paper import paper_problem

    problem = paper_problem("distance").replace(v_lim=limit, a_lim=limit, input_set=input_set,
                                                previous_inputs=np.zeros((3, 2)))
    seen = {}
    for method in ("scp", "scp-local", "ipopt", "fatrop", "slsqp"):
        try:
            result = rm.solve(problem, method=method)
        except rm.UnsupportedProblemError:
            continue  # refused by capability (FATROP on the norm set), never a wrong answer
        seen[method] = result.status
        if result.status == "optimal":
            speed, change = _over_limits(problem, result.inputs)
            assert speed <= 1e-6 + 1e-12 / limit and change <= 1e-6 + 1e-12 / (limit * problem.sample_time), \
                (method, speed, change)
    assert seen.get("scp") == "optimal"  # the toolkit's own method does find a plan inside such limits


def test_ci_docs_refuses_a_file_or_a_foreign_folder_as_outdir(tmp_path):
    """Finding 14: `.ci/docs` overwrote files in a non-empty OUTDIR and showed a traceback when
    OUTDIR was a file. Both are refused with one line before anything is installed or built."""
    script = Path(__file__).resolve().parents[1] / ".ci" / "docs"
    a_file = tmp_path / "site.html"
    a_file.write_text("mine")
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    for out in (a_file, foreign):
        done = subprocess.run(["bash", str(script), str(out)], capture_output=True, text=True, timeout=60)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and str(out) in done.stderr
    assert a_file.read_text() == "mine" and (foreign / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
