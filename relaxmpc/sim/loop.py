"""The closed loop: estimate, frame R, one MPC solve per sample, plant, log (SPEC §4).

Each sample: the estimator turns the plant's measurement into what the leader knows; the leader
predictor gives the leader's inputs over the horizon; the strategy builds the problem in frame R
(:class:`~relaxmpc.sim.strategies.MPCContext`); :func:`relaxmpc.solve` solves it, warm-started
from the previous plan shifted by one step; the plant applies the first inputs. Solvers never see
the simulator, and the simulator never builds a QP.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError
from ..modelling.models import SingleIntegrator
from ..solvers import METHODS, default_method, solve
from .estimators import PerfectMeasurement
from .leader import LeaderTracker
from .plant import SingleIntegratorPlant
from .scenario import SOLVE_MODES, Scenario
from .strategies import STRATEGIES, MPCContext

FAILED = ("solver_error", "infeasible", "invalid_input")


def rotation(angle: float) -> np.ndarray:
    """The 2 x 2 rotation matrix of ``angle`` (rad)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


@dataclass
class SimulationLog:
    """Everything recorded along a run, world frame unless stated.

    ``positions`` has K+1 rows (the robots' positions at t_0..t_K), ``inputs`` K rows (applied
    inputs), ``error`` the formation error at each state (SPEC §5), ``effort`` the per-robot
    quantity the energy metric sums, ``solver`` one dict per sample (status, objective,
    iterations, solve time, fallback, and the message of a failed solve).
    """

    scenario: Scenario
    strategy: str
    times: np.ndarray
    positions: np.ndarray
    inputs: np.ndarray
    commands: np.ndarray
    headings: np.ndarray
    error: np.ndarray
    solver: list[dict]
    plans: np.ndarray
    effort: np.ndarray | None = None
    states: np.ndarray | None = None
    estimates: list = field(default_factory=list)
    failures: int = 0
    first_failure: str = ""

    def metrics(self) -> dict:
        """The run's metrics (SPEC §5), a flat JSON-friendly dict.

        The formation error ``e(k)`` is measured on the points the MPC regulates (the plant's
        ``positions``: the robots, or their look-ahead points) against the distances the sample's
        problem targeted (a time-varying formation is followed as it changes).

        Returns
        -------
        dict
            - ``strategy`` (str), ``v_lim`` (m/s), ``steps`` (samples);
            - ``conv_time_s`` (s): the first time after which ``e < epsilon`` for good, ``inf``
              if never; ``converged`` (bool);
            - ``energy``: ``Σ_{k < k_conv} Σ_{i >= 1} ||u_i(k)||``, the applied follower inputs
              summed until convergence, no Te factor (SPEC §5);
            - ``final_error_m``, ``max_error_after_conv_m``, ``max_leader_distance_m`` (m);
            - ``mean_solve_time_s``, ``median_solve_time_s``, ``p95_solve_time_s`` (s, the whole
              solve call of each sample);
            - ``mean_iterations``, ``mean_qp_iterations``;
            - ``optimal_fraction`` (of the samples), ``fallbacks`` (samples that applied the
              shifted previous plan), ``solver_exceptions``, ``first_solver_error`` (str);
            - ``closed_loop_cost``: ``Σ_k J_k``, the sum of the samples' objectives;
            - a distributed run (strategy ``distributed-distance``) adds the ``distributed_*``
              summary of :func:`relaxmpc.metrics.distributed_summary`.
        """
        from ..metrics import summarize

        return summarize(self)

    def to_csv(self) -> str:
        """One row per sample: time, positions, applied inputs, error and solver statistics."""
        from ..results import table_text

        N = self.positions.shape[1]
        pos = [f"{c}{i}" for i in range(N) for c in ("px", "py")]
        inp = [f"{c}{i}" for i in range(N) for c in ("ux", "uy")]
        keys = ["status", "objective", "iterations", "qp_iterations", "solve_time_s", "fallback"]
        distributed = any("distributed" in r for r in self.solver)
        if distributed:
            keys += ["rounds", "messages", "bytes", "max_local_solve_s", "j_gap", "robots_out"]
        rows = []
        for k, t in enumerate(self.times):
            row = {"k": k, "t": f"{t:.4f}", "formation_error_m": float(self.error[k])}
            row.update(zip(pos, map(float, self.positions[k].ravel())))
            if k < len(self.inputs):
                row.update(zip(inp, map(float, self.inputs[k].ravel())))
                rec = self.solver[k]
                row.update(status=rec["status"], objective=float(rec["objective"]), iterations=rec["iterations"],
                           qp_iterations=rec["qp_iterations"], solve_time_s=f"{rec['solve_time']:.6f}",
                           fallback=int(rec["fallback"]))
                if distributed and "distributed" in rec:
                    d = rec["distributed"]
                    row.update(rounds=d["rounds"], messages=d["messages"], bytes=d["bytes"],
                               max_local_solve_s=f"{d['max_local_solve_s']:.6f}", j_gap=d.get("j_gap", float("nan")),
                               robots_out=" ".join(map(str, d["robots_out"])))
            rows.append(row)
        return table_text(rows, ["k", "t"] + pos + inp + ["formation_error_m"] + keys, digits=10)


class _BadChoice(Exception):
    def __init__(self, error: Exception):
        super().__init__(str(error))
        self.error = error


def check_solver_choice(method, backend, options: dict, where: str = "") -> None:
    """A closed loop's method, backend and options exist: an :class:`~relaxmpc.InvalidInputError` naming
    ``{where}solver.method``, ``.backend`` or ``.options`` otherwise (checked before the first
    sample, so that a typo is never a run of fallbacks). ``method`` None: only the backend."""
    from ..qp import ROUTES

    entry = METHODS.lookup(method, f"{where}solver.method") if isinstance(method, str) else None
    if backend is not None:
        ROUTES.lookup(backend, f"{where}solver.backend")
    if entry is not None:
        try:
            entry.make_settings({k: v for k, v in options.items() if k not in ("workspace", "initial_guess")})
        except InvalidInputError as exc:
            raise InvalidInputError(f"{where}solver.options", exc.problem) from None


def _check_choice(method, backend, options: dict) -> None:
    from ..errors import RelaxmpcError

    try:
        check_solver_choice(method, backend, options)
    except RelaxmpcError as exc:
        raise _BadChoice(exc) from None


def _solve_mode_options(method, options: dict, mode: str) -> None:
    """What the scenario's solve mode asks of the method: in ``"warm-start"`` mode one start from
    the warm start (``starts=1``, for methods that count starts), in ``"multi-start"`` mode the
    method's own default; a ``starts`` the user gave wins. Nothing else is added to the options."""
    entry = METHODS[method] if isinstance(method, str) and method in METHODS else None
    if entry is None or entry.settings is None:
        return
    fields = getattr(entry.settings, "__dataclass_fields__", {})
    counted = "starts" in fields and isinstance(fields["starts"].default, int)  # (IPOPT's is "given" | "best")
    if mode == "warm-start" and counted and "starts" not in entry.preset:
        options.setdefault("starts", 1)


def mpc_problem(scenario: Scenario, strategy: str, t: float, positions: np.ndarray,
                previous_inputs: np.ndarray, plan: np.ndarray | None = None, states: np.ndarray | None = None):
    """The MPC problem the leader solves at time ``t`` with perfect measurements (SPEC §3-4), in
    frame R, and the rotation that maps frame-R row vectors back to the world
    (``u_world = u_R @ rotation.T``).

    ``positions``, ``previous_inputs`` (N x 2), the optional warm-start ``plan`` (Nc x N-1 x 2) and
    the robots' full ``states`` (N x nx, for models with headings) are in the world frame.
    """
    sc = scenario.with_(strategy=strategy)
    positions = np.asarray(positions, float)
    measured = positions if states is None else np.column_stack([positions, np.asarray(states, float)[:, 2:]])
    estimate = PerfectMeasurement().update(t, 0, measured, {})
    context, _ = _context(sc, t, 0, estimate, np.asarray(previous_inputs, float), plan, None, _predictor(sc))
    return STRATEGIES[sc.strategy](context), context.rotation


def initial_problem(scenario: Scenario, strategy: str | None = None):
    """The MPC problem of ``scenario`` at t = 0 (the plant's initial state, all inputs zero)."""
    plant = scenario.plant or SingleIntegratorPlant()
    state = plant.initial_state(scenario)
    problem, _ = mpc_problem(scenario, strategy or scenario.strategy, 0.0, plant.positions(state),
                             np.zeros((scenario.n_robots, 2)), None, state if state.shape[1] > 2 else None)
    return problem


def _predictor(sc: Scenario):
    return sc.leader_predictor if sc.leader_predictor is not None else LeaderTracker(sc.path, sc.leader_gain)


def _takes_drift(predictor) -> bool:
    """Whether a leader predictor's ``predict`` accepts the leader's estimated ``drift``."""
    import inspect

    try:
        return "drift" in inspect.signature(predictor.predict).parameters
    except (TypeError, ValueError):
        return False


def _context(sc, t, k, estimate, previous, plan_world, drift, predictor):
    Rot = rotation(sc.path.heading(t))
    p = estimate.positions
    model = sc.model or SingleIntegrator()
    args = (t, p[0], previous[0], sc.prediction_horizon, sc.sample_time, sc.v_lim, sc.rate_limit)
    if drift is not None and _takes_drift(predictor):  # the leader's own estimated drift in its roll-out
        leader_world = predictor.predict(*args, drift=np.asarray(drift)[0])
    else:
        leader_world = predictor.predict(*args)
    previous_R = np.empty_like(previous)
    previous_R[0] = previous[0] @ Rot
    previous_R[1:] = model.inputs_to_frame(previous[1:], Rot)
    follower_states = None
    if model.state_dim > 2:
        if estimate.states is None:
            raise InvalidInputError("plant", f"model {model.name!r} needs the followers' full states; the plant "
                                             "reports positions only")
        follower_states = model.states_to_frame(estimate.states[1:, :model.state_dim], p[0], Rot)
    guess = None if plan_world is None else model.inputs_to_frame(plan_world, Rot)
    context = MPCContext(sc, t, k, (p - p[0]) @ Rot, previous_R, leader_world @ Rot, guess, follower_states,
                         None if drift is None else drift @ Rot, estimate, Rot)
    return context, leader_world


def simulate(scenario: Scenario, strategy: str | None = None, method=None, backend: str | None = None,
             solver_options: dict | None = None, progress: bool = False, solve_fn=None, plant=None,
             estimator=None, leader_predictor=None, builder=None, solve_mode: str | None = None,
             controller=None) -> SimulationLog:
    """Run the closed loop with one MPC solve per sample.

    Parameters
    ----------
    scenario : Scenario
    strategy : str, optional
        A registered strategy (default: the scenario's).
    method, backend, solver_options :
        Passed to :func:`relaxmpc.solve` (default: the scenario's).
    solve_mode : {"multi-start", "warm-start"}, optional
        Default the scenario's (``"multi-start"``): the method's default starts at every sample
        (the shifted previous plan among them), or the warm start alone (``starts=1``); a
        ``starts`` in ``solver_options`` wins.
    progress : bool
        Show a progress bar.
    solve_fn : callable, optional
        Replaces :func:`relaxmpc.solve` (fault injection in tests).
    plant : Plant, optional
        Overrides the scenario's (see :mod:`relaxmpc.sim.plant`).
    estimator : Estimator, optional
        Overrides the scenario's (see :mod:`relaxmpc.sim.estimators`).
    leader_predictor : optional
        Overrides the scenario's (see :mod:`relaxmpc.sim.leader`).
    builder : callable, optional
        ``builder(context) -> MPCProblem``, replacing the strategy's builder.
    controller : callable, optional
        ``controller(problem, context) -> SolveResult`` in place of :func:`relaxmpc.solve` (e.g. a
        :class:`~relaxmpc.DistributedController`); the strategy ``"distributed-distance"`` makes
        one from the scenario's ``distributed`` settings. It is reset before the run and closed
        after it.

    Returns
    -------
    SimulationLog

    Notes
    -----
    When a solve fails (an exception, solver error, infeasible, or non-finite inputs) the loop
    applies the previous plan shifted by one step and records the fallback; exceptions are
    counted, the first message is kept in the log and the metrics, and a warning is given once.
    """
    from .scenario import Scenario

    if not isinstance(scenario, Scenario):
        raise InvalidInputError("scenario", f"must be a relaxmpc Scenario, got {type(scenario).__name__}")
    sc = scenario
    name = strategy or sc.strategy
    if builder is None:
        builder = STRATEGIES.lookup(name, "strategy")
    method = method if method is not None else sc.method
    mode = solve_mode if solve_mode is not None else sc.solve_mode
    if mode not in SOLVE_MODES:
        raise InvalidInputError("solve_mode", f"must be one of {', '.join(SOLVE_MODES)}, got {mode!r}")
    backend = backend if backend is not None else sc.backend
    options = dict(sc.solver_options)
    options.update(solver_options or {})
    options.setdefault("workspace", {})  # this run's own QPs: reproducible runs
    solve_fn = solve_fn or solve
    if controller is None and name == "distributed-distance":
        from ..distributed.controller import controller_for

        controller = controller_for(sc.distributed)
    if controller is not None:
        controller.reset(sc)
    plant = plant or sc.plant or SingleIntegratorPlant()
    estimator = copy.deepcopy(estimator or sc.estimator or PerfectMeasurement())
    estimator.reset(sc)
    predictor = leader_predictor or _predictor(sc)
    model = sc.model or SingleIntegrator()
    model.frame_kinds()  # a model that does not declare how its states enter frame R is refused here
    if model.input_dim != 2:
        raise InvalidInputError("model", f"the closed loop handles planar inputs per robot; model {model.name!r} "
                                         f"has {model.input_dim}")
    try:
        log = _run(sc, name, builder, method, mode, backend, options, solve_fn, plant, estimator, predictor, model,
                   progress, controller)
    finally:
        if controller is not None and hasattr(controller, "close"):
            controller.close()
    return log


def _run(sc, name, builder, method, mode, backend, options, solve_fn, plant, estimator, predictor, model, progress,
         controller) -> SimulationLog:
    N, K, Te, Nc = sc.n_robots, sc.steps, sc.sample_time, sc.control_horizon
    state = plant.initial_state(sc)
    positions = np.empty((K + 1, N, 2))
    controlled = np.empty((K + 1, N, 2))  # the points the MPC regulates (plant.positions)
    targets = np.tile(np.asarray(sc.formation.distances, dtype=float), (K + 1, 1))  # what each sample aimed at
    edges = tuple(tuple(e) for e in sc.formation.graph.edges)
    states = np.empty((K + 1,) + state.shape) if state.shape[1] > 2 else None
    inputs = np.zeros((K, N, 2))
    commands = np.zeros((K, N, 2))
    effort = np.zeros((K, N))
    headings = np.zeros(K)
    plans = np.zeros((K, Nc, N - 1, 2))
    records: list[dict] = []
    estimates: list = []
    previous = np.zeros((N, 2)) if sc.initial_inputs is None else np.array(sc.initial_inputs, dtype=float)
    plan_world: np.ndarray | None = None
    predicted_positions = None
    failures, first_failure = 0, ""
    first_method = None

    iterator = range(K)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"{name} v_lim={sc.v_lim:g}", leave=False)
    for k in iterator:
        t = k * Te
        positions[k] = plant.body_positions(state)
        if states is not None:
            states[k] = state
        measured = plant.positions(state)
        controlled[k] = measured
        measured_full = np.column_stack([measured, state[:, 2:]]) if state.shape[1] > 2 else measured
        estimate = estimator.update(t, k, measured_full, {"sample_time": Te, "predicted_positions": predicted_positions,
                                                          "previous_inputs": previous})
        if estimate.drift is not None:
            estimates.append(np.array(estimate.drift))
        shifted_world = None
        if plan_world is not None:
            shifted_world = np.concatenate([plan_world[1:], plan_world[-1:]], axis=0)
        context, leader_world = _context(sc, t, k, estimate, previous, shifted_world, estimate.drift, predictor)
        Rot = context.rotation
        headings[k] = sc.path.heading(t)
        started = time.perf_counter()
        try:
            problem = builder(context)
            targets[k] = _targeted(problem, edges, targets[k])
            if controller is not None:
                first_method = "controller"
            if first_method is None:
                first_method = method or default_method(problem)
                _solve_mode_options(first_method, options, mode)
                if solve_fn is solve:
                    _check_choice(first_method, backend, options)
            if controller is not None:
                result = controller(problem, context)
            else:
                result = solve_fn(problem, method=method, backend=backend, **options)
            status, U = result.status, np.asarray(result.inputs, dtype=float)
            # SPEC §5: the wall time of the solve alone (the whole solve call); the time spent
            # inside the QP solver is kept beside it
            record = dict(status=status, objective=float(result.objective), iterations=int(result.iterations),
                          qp_iterations=int(result.qp_iterations), solve_time=time.perf_counter() - started,
                          qp_time=float(result.solve_time), fallback=False)
            if "distributed" in result.stats:
                record["distributed"] = result.stats["distributed"]
            leader_now = Rot @ problem.leader_inputs[0]
        except _BadChoice as exc:  # a misspelled method, backend or option: no sample can run
            raise exc.error from None
        except Exception as exc:  # a crashed solve must not stop the loop
            status, U = "solver_error", np.full((Nc, N - 1, 2), np.nan)
            message = f"{type(exc).__name__}: {' '.join(str(exc).split())}"[:300]
            record = dict(status=status, objective=np.nan, iterations=0, qp_iterations=0,
                          solve_time=time.perf_counter() - started, qp_time=0.0, fallback=False, message=message)
            failures += 1
            if failures == 1:
                first_failure = message
                warnings.warn(f"simulate: the MPC solve raised at t = {t:g} s ({message}); falling back to the "
                              "previous plan (counted in the metrics)", RuntimeWarning, stacklevel=3)
            leader_now = leader_world[0]
            problem = None
        unusable = status in FAILED or U.shape != (Nc, N - 1, 2) or not np.all(np.isfinite(U))
        if not unusable and status != "optimal" and problem is not None:
            unusable = problem.constraint_violation(U) > 1e-6  # e.g. max_iterations: use it only if feasible
        if unusable:
            record["fallback"] = True
            U_world = shifted_world if shifted_world is not None else np.repeat(previous[1:][None], Nc, axis=0)
        else:
            U_world = model.inputs_from_frame(U, Rot)
        if hasattr(predictor, "actual"):
            leader_now = predictor.actual(t, estimate.positions[0], previous[0], Te, sc.v_lim, sc.rate_limit)
        records.append(record)
        plan_world = U_world
        plans[k] = U_world
        command = np.vstack([leader_now, U_world[0]])
        commands[k] = command
        effort_state = state
        state, applied = plant.apply(t, k, state, command, previous, sc)
        inputs[k] = applied
        effort[k] = plant.effort(applied, effort_state)
        predicted_positions = _one_step(model, estimate, applied, leader_world[0], Te)
        previous = applied

    positions[K] = plant.body_positions(state)
    controlled[K] = plant.positions(state)
    targets[K] = targets[K - 1] if K else targets[K]
    if states is not None:
        states[K] = state
    from ..metrics import formation_error

    # the error of the points the MPC regulates against the formation each sample targeted
    error = formation_error(controlled, sc.formation, targets)
    times = Te * np.arange(K + 1)
    return SimulationLog(sc, name if isinstance(name, str) else "custom", times, positions, inputs, commands,
                         headings, error, records, plans, effort, states, estimates, failures, first_failure)


def _targeted(problem, edges: tuple, default: np.ndarray) -> np.ndarray:
    """The distances a sample's problem aimed at on the scenario's edges (a time-varying formation
    changes them), else ``default``."""
    d = getattr(problem, "desired_distances", None)
    mine = getattr(problem, "edges", None)
    if d is None or mine is None:
        return default
    d = np.asarray(d, dtype=float)
    if tuple(tuple(e) for e in mine) == edges and d.shape == default.shape:
        return d
    lookup = {tuple(e): float(v) for e, v in zip(mine, d)}
    return np.array([lookup.get(e, default[i]) for i, e in enumerate(edges)])


def _one_step(model, estimate, applied, leader_predicted, Te) -> np.ndarray:
    """Where the prediction model puts each robot one sample later, without a disturbance: the
    estimate's positions moved by the inputs the MPC assumed (for the leader, its predicted input)."""
    p = estimate.positions
    out = np.array(p, dtype=float)
    out[0] = p[0] + Te * leader_predicted
    if isinstance(model, SingleIntegrator) or estimate.states is None:
        out[1:] = p[1:] + Te * applied[1:]
    else:
        states = estimate.states[1:, :model.state_dim]
        out[1:] = model.positions(model.step(states, applied[1:], Te))
    return out
