"""The closed loop: leader tracking, frame R, one MPC solve per sample, plant, log (SPEC §4)."""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InvalidInputError
from ..formation import Formation
from ..problems import CentroidMPC, DistanceMPC
from ..solvers import solve
from .leader import LeaderTracker, SinePath
from .plant import saturate, step

STRATEGIES = ("distance", "centroid")
FAILED = ("solver_error", "infeasible", "invalid_input")


def rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class Scenario:
    """Everything a closed-loop run needs besides the strategy (defaults: SPEC §4, Table I)."""

    formation: Formation
    initial_positions: np.ndarray
    path: SinePath = field(default_factory=SinePath)
    duration: float = 10.0
    sample_time: float = 0.05
    prediction_horizon: int = 20
    control_horizon: int = 4
    q: float = 1.0
    r: float = 0.05
    v_lim: float = 5.0
    a_lim: float = 15.0
    leader_gain: float = 2.0
    input_set: str = "box"
    epsilon: float = 0.05
    name: str = "paper"

    def __post_init__(self) -> None:
        p = np.asarray(self.initial_positions, dtype=float)
        if p.shape != (self.formation.graph.n_robots, 2):
            raise InvalidInputError(
                "initial_positions", f"must be {self.formation.graph.n_robots} x 2, got {p.shape}"
            )
        if not np.all(np.isfinite(p)):
            raise InvalidInputError("initial_positions", "contains NaN or infinite values")
        object.__setattr__(self, "initial_positions", p)
        for name in ("duration", "sample_time", "v_lim", "a_lim", "epsilon"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise InvalidInputError(name, f"must be positive and finite, got {value}")

    @property
    def steps(self) -> int:
        return int(round(self.duration / self.sample_time))

    @property
    def rate_limit(self) -> float:
        return self.a_lim * self.sample_time

    def with_(self, **changes) -> Scenario:
        return replace(self, **changes)


def paper_scenario(v_lim: float = 5.0, **changes) -> Scenario:
    """SPEC §4: leader at (0, 1), followers at (-1.5, 1) and (1.5, 1), isosceles triangle ahead."""
    base = Scenario(
        formation=Formation.isosceles(leg=1.5, apex_deg=90.0, ahead=True),
        initial_positions=np.array([[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0]]),
        v_lim=v_lim,
    )
    return replace(base, **changes)


@dataclass
class SimulationLog:
    """Everything recorded along a run, world frame unless stated.

    ``positions`` has K+1 rows (the states at t_0..t_K), ``inputs`` K rows (applied inputs),
    ``error`` the formation error at each state (SPEC §5), ``solver`` one dict per sample.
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

    def metrics(self) -> dict:
        from ..metrics import summarize

        return summarize(self)

    def to_csv(self) -> str:
        """One row per sample: time, positions, applied inputs, error and solver statistics."""
        N = self.positions.shape[1]
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        header = ["k", "t"] + [f"{c}{i}" for i in range(N) for c in ("px", "py")]
        header += [f"{c}{i}" for i in range(N) for c in ("ux", "uy")]
        keys = ["status", "objective", "iterations", "qp_iterations", "solve_time_s", "fallback"]
        header += ["formation_error_m"] + keys
        writer.writerow(header)
        for k, t in enumerate(self.times):
            row = [k, f"{t:.4f}"] + [f"{v:.10g}" for v in self.positions[k].ravel()]
            if k < len(self.inputs):
                row += [f"{v:.10g}" for v in self.inputs[k].ravel()]
                rec = self.solver[k]
                tail = [rec["status"], f"{rec['objective']:.10g}", rec["iterations"],
                        rec["qp_iterations"], f"{rec['solve_time']:.6f}", int(rec["fallback"])]
            else:
                row += [""] * (2 * N)
                tail = [""] * len(keys)
            writer.writerow(row + [f"{self.error[k]:.10g}"] + tail)
        return out.getvalue()


def mpc_problem(scenario: Scenario, strategy: str, t: float, positions: np.ndarray,
                previous_inputs: np.ndarray, plan: np.ndarray | None = None):
    """The MPC problem the leader solves at time ``t`` (SPEC §3-4), in frame R.

    ``positions`` and ``previous_inputs`` (N x 2) and the optional warm-start ``plan``
    (Nc x N-1 x 2) are in the world frame; returns ``(problem, rotation)`` where the rotation
    maps frame-R row vectors back to the world (``u_world = u_R @ rotation.T``).
    """
    sc = scenario
    Rot = rotation(sc.path.heading(t))
    leader = LeaderTracker(sc.path, sc.leader_gain)
    leader_world = leader.predict(t, positions[0], previous_inputs[0], sc.prediction_horizon,
                                  sc.sample_time, sc.v_lim, sc.rate_limit)
    data = dict(
        positions=(positions - positions[0]) @ Rot, previous_inputs=previous_inputs @ Rot,
        leader_inputs=leader_world @ Rot, initial_guess=None if plan is None else plan @ Rot,
        prediction_horizon=sc.prediction_horizon, control_horizon=sc.control_horizon,
        sample_time=sc.sample_time, q=sc.q, r=sc.r, v_lim=sc.v_lim, a_lim=sc.a_lim,
        input_set=sc.input_set,
    )
    if strategy == "distance":
        return DistanceMPC.from_formation(sc.formation, **data), Rot
    return CentroidMPC.from_formation(sc.formation, **data), Rot


WARM_STARTED = ("scp", "scp-gn", "scp-convex", "scp-newton")  # single-start in the closed loop


def simulate(scenario: Scenario, strategy: str = "distance", method: str | None = None,
             backend: str | None = None, solver_options: dict | None = None,
             progress: bool = False, solve_fn=None) -> SimulationLog:
    """Run the closed loop of SPEC §4 with one MPC solve per sample.

    Each MPC is warm-started from the previous plan shifted by one step (rotated into the new
    frame R), and SCP runs from that warm start alone (``starts=1`` unless ``solver_options``
    says otherwise): the default's extra starts would let the plan jump between the mirror-image
    basins of the distance objective from one sample to the next. When a solve fails (solver
    error, infeasible, or non-finite inputs) the loop falls back to that shifted plan and records
    the fallback. ``solve_fn`` replaces
    :func:`relaxmpc.solve` (fault injection in tests).
    """
    if strategy not in STRATEGIES:
        raise InvalidInputError("strategy", f"must be one of {STRATEGIES}, got {strategy!r}")
    solve_fn = solve_fn or solve
    solver_options = dict(solver_options or {})
    solver_options.setdefault("workspace", {})  # this run's own QPs: reproducible runs
    if strategy == "distance" and (method or "scp") in WARM_STARTED:
        solver_options.setdefault("starts", 1)
    sc = scenario
    N, K, Te, Nc = sc.formation.graph.n_robots, sc.steps, sc.sample_time, sc.control_horizon
    positions = np.empty((K + 1, N, 2))
    positions[0] = sc.initial_positions
    inputs = np.zeros((K, N, 2))
    commands = np.zeros((K, N, 2))
    headings = np.zeros(K)
    plans = np.zeros((K, Nc, N - 1, 2))
    records: list[dict] = []
    previous = np.zeros((N, 2))
    plan_world: np.ndarray | None = None  # last plan, world frame

    iterator = range(K)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc=f"{strategy} v_lim={sc.v_lim:g}", leave=False)
    for k in iterator:
        t = k * Te
        p = positions[k]
        shifted_world = None
        if plan_world is not None:
            shifted_world = np.concatenate([plan_world[1:], plan_world[-1:]], axis=0)
        problem, Rot = mpc_problem(sc, strategy, t, p, previous, shifted_world)
        headings[k] = sc.path.heading(t)
        leader_now = Rot @ problem.leader_inputs[0]
        started = time.perf_counter()
        try:
            result = solve_fn(problem, method=method, backend=backend, **solver_options)
            status, U = result.status, np.asarray(result.inputs, dtype=float)
            # SPEC §5: the wall time of the solve alone (the whole solve call); the time spent
            # inside the QP solver is kept beside it
            record = dict(status=status, objective=float(result.objective),
                          iterations=int(result.iterations), qp_iterations=int(result.qp_iterations),
                          solve_time=time.perf_counter() - started, qp_time=float(result.solve_time),
                          fallback=False)
        except Exception as exc:  # a crashed solve must not stop the loop
            status, U = "solver_error", np.full((Nc, N - 1, 2), np.nan)
            record = dict(status=status, objective=np.nan, iterations=0, qp_iterations=0,
                          solve_time=time.perf_counter() - started, qp_time=0.0, fallback=False,
                          message=str(exc))
        unusable = status in FAILED or not np.all(np.isfinite(U))
        if not unusable and status != "optimal":  # e.g. max_iterations: use it only if feasible
            unusable = problem.constraint_violation(U) > 1e-6
        if unusable:
            record["fallback"] = True
            if shifted_world is not None:
                U_world = shifted_world
            else:
                U_world = np.repeat(previous[1:][None], Nc, axis=0)
        else:
            U_world = U @ Rot.T
        records.append(record)
        plan_world = U_world
        plans[k] = U_world
        command = np.vstack([leader_now, U_world[0]])
        commands[k] = command
        applied = saturate(command, previous, sc.v_lim, sc.rate_limit)
        inputs[k] = applied
        positions[k + 1] = step(p, applied, Te)
        previous = applied

    from ..metrics import formation_error

    error = formation_error(positions, sc.formation)
    times = Te * np.arange(K + 1)
    return SimulationLog(sc, strategy, times, positions, inputs, commands, headings, error, records, plans)
