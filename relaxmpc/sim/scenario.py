"""Closed-loop scenarios: the :class:`~relaxmpc.Scenario` dataclass and its TOML schema
(``relaxmpc simulate --scenario FILE``; sweep configurations use the same schema).

Schema (every key optional unless marked; unknown keys are refused)::

    name = "paper"
    strategy = "distance"            # a registered strategy (relaxmpc.STRATEGIES)
    duration = 10.0                  # s
    sample_time = 0.05               # s
    epsilon = 0.05                   # m, convergence threshold
    [horizon]     prediction = 20, control = 4
    [weights]     q = 1.0, r = 0.05
    [limits]      v_lim = 5.0, a_lim = 15.0, input_set = "box"
    [formation]   kind = "isosceles" (leg, apex_deg, ahead) | "polygon" (n, side) |
                  "positions" (positions) | "distances" (n, edges, distances);
                  graph = "complete" | "minimally-rigid" | [[i, j], ...]
    [initial]     positions = [[x, y], ...]  (required unless kind = "line": spacing, offset);
                  headings_deg = [...]  (unicycle plants)
    [path]        kind = "sine" | "line" | "circle" | "polyline" | a registered path, and its fields
    [leader]      gain = 2.0
    [model]       the MPC's prediction model: kind = "single-integrator" | "unicycle" | ...
    [plant]       kind = "single-integrator" (drift = [[vx, vy], ...]) | "unicycle" | ...
    [estimator]   kind = "perfect" | "delayed" (delay) | "drift" (gain)
    [[costs]]     extra cost terms: kind = "bearing" | ... and the term's fields
    [[constraints]] extra constraints: kind = "bearing-cone" | "minimum-distance" | ...
    [solver]      method, backend, options = { ... }
    [distributed] strategy "distributed-distance": coordination, rounds, tolerance, damping, penalty,
                  transport, delay_samples, loss_probability, ... (relaxmpc.DistributedSettings)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace
from pathlib import Path as FilePath

import numpy as np

from ..checks import array, positive
from ..distributed.settings import DistributedSettings
from ..errors import InvalidInputError
from ..modelling.constraints import CONSTRAINTS
from ..modelling.formation import Formation, Graph
from ..modelling.models import MODELS
from ..modelling.template import DEFAULTS, FIELDS, ProblemTemplate
from ..modelling.terms import COSTS
from ..registry import build_from
from .estimators import ESTIMATORS
from .paths import PATHS, Path, SinePath
from .plant import PLANTS, ConstantDrift, SingleIntegratorPlant

SOLVE_MODES = ("multi-start", "warm-start")


_RUN_FIELDS = ("formation", "initial_positions", "path", "duration", "leader_gain", "epsilon", "name", "strategy",
               "plant", "estimator", "leader_predictor", "initial_headings", "initial_inputs", "method", "backend",
               "solver_options", "solve_mode", "problem", "distributed")


@dataclass(frozen=True, init=False)
class Scenario:
    """Everything a closed-loop run needs (defaults: SPEC §4, Table I).

    The MPC problem the strategy builds at every sample is given by ``problem``, a
    :class:`~relaxmpc.ProblemTemplate` (horizons, sample time, weights, limits, model, extra parts);
    its fields may also be given directly (``Scenario(..., v_lim=3.0)`` is
    ``Scenario(..., problem=ProblemTemplate(v_lim=3.0))``) and read as attributes of the scenario
    (``scenario.v_lim``).

    Attributes
    ----------
    formation : Formation
        The desired formation (frame R; row 0 the leader).
    initial_positions : array (N, 2)
        World-frame positions at t = 0 (m).
    path : Path
        The leader's reference path.
    duration : float
        Seconds simulated.
    leader_gain : float
        k_p of the leader's tracking law (1/s).
    epsilon : float
        Convergence threshold of the formation error (m).
    name : str
        The scenario's name (shown in logs and tables).
    strategy : str
        A registered strategy (the problem builder).
    problem : ProblemTemplate
        The MPC problem less the measured data (SPEC §3 defaults). Its fields read as the
        scenario's own: ``sample_time`` (s), ``prediction_horizon`` and ``control_horizon``
        (steps), ``q`` and ``r`` (weights), ``v_lim`` (m/s), ``a_lim`` (m/s²), ``input_set``,
        ``input_limits``, ``model``, ``extra_costs``, ``extra_constraints`` (see
        :class:`~relaxmpc.ProblemTemplate`); ``rate_limit = a_lim * sample_time`` (m/s per step).
    plant : Plant, optional
        Default :class:`~relaxmpc.sim.plant.SingleIntegratorPlant` (SPEC §1).
    estimator : Estimator, optional
        Default: perfect measurement.
    leader_predictor : optional
        An object with ``predict(t, position, previous_input, steps, Te, v_lim, rate)`` (and
        optionally ``actual(...)``); default the tracking law rolled forward.
    initial_headings : sequence of float, optional
        Headings at t = 0 (rad, world frame) for plants with headings.
    initial_inputs : array (N, 2), optional
        The inputs applied just before t = 0 (m/s, world frame; default all zero, robots at rest):
        the first sample's rate limits and Δu are counted from them.
    method : str, optional
        The solve method the loop uses (an argument of :func:`~relaxmpc.simulate` overrides it).
    backend : str, optional
        The QP route the loop uses.
    solver_options : dict
        Options of the method; the loop adds nothing to them.
    solve_mode : str
        ``"multi-start"`` (default: the method's default starts at every sample, the best kept) or
        ``"warm-start"`` (the shifted previous plan alone, ``starts=1``). See
        ``paper_figs/table2_modes.csv`` for the measurements behind the default.
    """

    formation: Formation
    initial_positions: np.ndarray
    path: Path = field(default_factory=SinePath)
    duration: float = 10.0
    leader_gain: float = 2.0
    epsilon: float = 0.05
    name: str = "paper"
    strategy: str = "distance"
    plant: object | None = None
    estimator: object | None = None
    leader_predictor: object | None = None
    initial_headings: tuple | None = None
    initial_inputs: np.ndarray | None = None
    method: str | None = None
    backend: str | None = None
    solver_options: dict = field(default_factory=dict)
    solve_mode: str = "multi-start"
    problem: ProblemTemplate = DEFAULTS
    distributed: DistributedSettings | None = None

    def __init__(self, formation, initial_positions, path=None, duration=10.0, leader_gain=2.0, epsilon=0.05,
                 name="paper", strategy="distance", plant=None, estimator=None, leader_predictor=None,
                 initial_headings=None, initial_inputs=None, method=None, backend=None, solver_options=None,
                 solve_mode="multi-start", problem=None, distributed=None, **template):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        unknown = set(template) - set(TEMPLATE_FIELDS)
        if unknown:
            raise InvalidInputError(sorted(unknown)[0], "is not a scenario field nor a problem-template field")
        if problem is None:
            problem = DEFAULTS
        if not isinstance(problem, ProblemTemplate):
            raise InvalidInputError("problem", f"must be a ProblemTemplate, got {type(problem).__name__}")
        if template:
            problem = problem.replace(**template)
        for key, value in (("formation", formation), ("initial_positions", initial_positions),
                           ("path", SinePath() if path is None else path), ("duration", duration),
                           ("leader_gain", leader_gain), ("epsilon", epsilon), ("name", name), ("strategy", strategy),
                           ("plant", plant), ("estimator", estimator), ("leader_predictor", leader_predictor),
                           ("initial_headings", initial_headings), ("initial_inputs", initial_inputs),
                           ("method", method), ("backend", backend),
                           ("solver_options", {} if solver_options is None else solver_options),
                           ("solve_mode", solve_mode), ("problem", problem), ("distributed", distributed)):
            set_(key, value)
        self.__post_init__()

    def __post_init__(self) -> None:
        if not isinstance(self.formation, Formation):
            raise InvalidInputError("formation", f"must be a Formation, got {type(self.formation).__name__}")
        try:
            p = np.asarray(self.initial_positions, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInputError("initial_positions", "must be an N x 2 array of numbers") from None
        if p.shape != (self.formation.graph.n_robots, 2):
            raise InvalidInputError(
                "initial_positions", f"must be {self.formation.graph.n_robots} x 2, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise InvalidInputError("initial_positions", "contains NaN or infinite values")
        object.__setattr__(self, "initial_positions", p)
        for name in ("duration", "epsilon"):
            positive(name, getattr(self, name))
        if isinstance(self.leader_gain, bool) or not isinstance(self.leader_gain, numbers.Real) or \
                not math.isfinite(self.leader_gain) or self.leader_gain < 0:
            raise InvalidInputError("leader.gain", f"must be a non-negative number, got {self.leader_gain!r}")
        if not isinstance(self.path, Path):
            raise InvalidInputError("path", f"must be a relaxmpc Path, got {type(self.path).__name__}")
        if self.solve_mode not in SOLVE_MODES:
            raise InvalidInputError("solver.mode", f"must be one of {', '.join(SOLVE_MODES)}, got {self.solve_mode!r}")
        if not isinstance(self.solver_options, dict):
            raise InvalidInputError("solver.options", "must be a table of option names and values")
        if isinstance(self.distributed, dict):
            object.__setattr__(self, "distributed", DistributedSettings.from_dict(self.distributed))
        elif self.distributed is not None and not isinstance(self.distributed, DistributedSettings):
            raise InvalidInputError("distributed", "must be DistributedSettings or a table, got "
                                                   f"{type(self.distributed).__name__}")
        from ..limits import check_problem_size, check_steps

        check_problem_size(len(p), self.prediction_horizon, self.control_horizon)

        steps = self.duration / self.sample_time
        if steps < 1:
            raise InvalidInputError("duration", f"must cover at least one sample of {self.sample_time:g} s, "
                                                f"got {self.duration!r}")
        check_steps(int(round(steps)), "duration")
        if self.initial_headings is not None:
            h = np.asarray(self.initial_headings, dtype=float).reshape(-1)
            if h.size != len(p) or not np.all(np.isfinite(h)):
                raise InvalidInputError("initial.headings_deg", f"needs {len(p)} finite headings")
            object.__setattr__(self, "initial_headings", tuple(h.tolist()))
        if self.initial_inputs is not None:
            object.__setattr__(self, "initial_inputs", array("initial.inputs", self.initial_inputs, (len(p), 2)))

    @property
    def steps(self) -> int:
        """The number of samples, ``duration / sample_time``."""
        return int(round(self.duration / self.sample_time))

    @property
    def rate_limit(self) -> float:
        """The input change allowed per sample, ``a_lim * sample_time`` (m/s)."""
        return self.problem.rate_limit

    def robot_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Each robot's speed limit and input change per sample ``(v (N,), rate (N,))`` for the
        plant's saturation: the leader's are ``v_lim`` and ``rate_limit``; a follower's are its own
        when the template's ``input_limits`` are per-robot norm limits, else the leader's."""
        n = self.n_robots
        v, rate = np.full(n, float(self.v_lim)), np.full(n, float(self.rate_limit))
        lim = self.problem.input_limits
        if lim is not None and lim.set == "norm" and lim.n_robots == n - 1:
            _, upper, step = lim.rows(n - 1)
            v[1:], rate[1:] = upper[:, 0], step[:, 0]
        return v, rate

    @property
    def n_robots(self) -> int:
        """N, the leader included."""
        return self.formation.graph.n_robots

    def with_(self, **changes) -> Scenario:
        """A copy with some fields changed, problem-template fields included (validated again)."""
        return replace(self, **changes)


TEMPLATE_FIELDS = tuple(f for f in FIELDS)


def _template_property(name: str):
    return property(lambda self: getattr(self.problem, name),
                    doc=f"The problem template's ``{name}`` (:class:`~relaxmpc.ProblemTemplate`).")


for _name in TEMPLATE_FIELDS:
    setattr(Scenario, _name, _template_property(_name))


def paper_scenario(v_lim: float | None = None, **changes) -> Scenario:
    """SPEC §4: leader at (0, 1), followers at (-1.5, 1) and (1.5, 1), isosceles triangle ahead;
    ``v_lim`` and the other arguments change the scenario's (or its problem template's) fields."""
    base = Scenario(
        formation=Formation.isosceles(leg=1.5, apex_deg=90.0, ahead=True),
        initial_positions=np.array([[0.0, 1.0], [-1.5, 1.0], [1.5, 1.0]]),
    )
    if v_lim is not None:
        changes["v_lim"] = v_lim
    return replace(base, **changes) if changes else base


# ---------------------------------------------------------------------------- the TOML schema
TOP_KEYS = {"name", "strategy", "duration", "sample_time", "epsilon", "horizon", "weights", "limits", "formation",
            "initial", "path", "leader", "model", "plant", "estimator", "costs", "constraints", "solver",
            "distributed"}


def _table(data: dict, key: str, keys: set, where: str = "") -> dict:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise InvalidInputError(f"{where}{key}", "must be a table")
    unknown = set(value) - keys
    if unknown:
        raise InvalidInputError(f"{where}{key}.{sorted(unknown)[0]}", f"unknown key; known: {', '.join(sorted(keys))}")
    return value


def _graph(spec, n: int, where: str):
    if spec is None or spec == "complete":
        return None
    if spec == "minimally-rigid":
        return Graph.minimally_rigid(n).edges
    if isinstance(spec, list) and all(isinstance(e, list) and len(e) == 2 for e in spec):
        return [tuple(e) for e in spec]
    raise InvalidInputError(f"{where}graph", f"must be 'complete', 'minimally-rigid' or a list of [i, j], got {spec!r}"
                            [:120])


def formation_from_dict(spec: dict, where: str = "formation.") -> Formation:
    """A :class:`~relaxmpc.modelling.formation.Formation` from a ``[formation]`` table."""
    kind = spec.get("kind", "isosceles")
    allowed = {"isosceles": {"kind", "leg", "apex_deg", "ahead"}, "polygon": {"kind", "n", "side", "graph"},
               "positions": {"kind", "positions", "graph"}, "distances": {"kind", "n", "edges", "distances"}}
    if kind not in allowed:
        raise InvalidInputError(f"{where}kind", f"must be one of {', '.join(allowed)}, got {kind!r}"[:100])
    unknown = set(spec) - allowed[kind]
    if unknown:
        raise InvalidInputError(f"{where}{sorted(unknown)[0]}", f"unknown key for kind {kind!r}")
    if kind == "isosceles":
        leg, apex, ahead = spec.get("leg", 1.5), spec.get("apex_deg", 90.0), spec.get("ahead", True)
        positive(f"{where}leg", leg)
        positive(f"{where}apex_deg", apex)
        if not isinstance(ahead, bool):
            raise InvalidInputError(f"{where}ahead", "must be true or false")
        return Formation.isosceles(leg=leg, apex_deg=apex, ahead=ahead)
    if kind == "polygon":
        n, side = spec.get("n", 5), spec.get("side", 1.5)
        positive(f"{where}n", n, integer=True)
        positive(f"{where}side", side)
        return Formation.regular_polygon(n, side, _graph(spec.get("graph"), n, where))
    if kind == "positions":
        positions = spec.get("positions")
        if positions is None:
            raise InvalidInputError(f"{where}positions", "is required")
        p = np.asarray(positions, dtype=float)
        return Formation.from_positions(p, _graph(spec.get("graph"), len(p), where))
    n = spec.get("n")
    positive(f"{where}n", n, integer=True)
    return Formation.from_distances(n, spec.get("edges", []), spec.get("distances", []))


def _floats(value, field: str) -> np.ndarray:
    """``value`` as a float array, or an error naming ``field`` (strings, nested tables)."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(field, f"must be numbers, got {value!r}"[:100]) from None


def _initial(spec: dict, formation: Formation) -> tuple[np.ndarray, tuple | None]:
    n = formation.graph.n_robots
    headings = spec.get("headings_deg")
    headings = None if headings is None else tuple(np.deg2rad(_floats(headings, "initial.headings_deg")).tolist())
    if spec.get("kind") == "line":
        spacing, offset = spec.get("spacing", 1.5), spec.get("offset", [0.0, 1.0])
        positive("initial.spacing", spacing)
        line = np.array([[0.0, 0.0]] + [[spacing * ((k + 2) // 2) * (-1) ** (k + 1), 0.0] for k in range(n - 1)])
        return line + _floats(offset, "initial.offset"), headings
    if "positions" not in spec:
        raise InvalidInputError("initial.positions", "is required (or kind = 'line')")
    return _floats(spec["positions"], "initial.positions"), headings


def _parts(items, registry, where: str) -> tuple:
    if not isinstance(items, list):
        raise InvalidInputError(where, "must be an array of tables ([[...]])")
    return tuple(build_from(registry, item, f"{where}[{i}]") for i, item in enumerate(items))


def _plant(spec: dict, where: str = "plant"):
    spec = dict(spec)
    if spec.get("kind") == "single-integrator" and "drift" in spec:
        drift = _floats(spec.pop("drift"), f"{where}.drift")
        return SingleIntegratorPlant(disturbance=ConstantDrift(drift))
    if "plant" in spec and isinstance(spec["plant"], dict):
        spec["plant"] = _plant(spec["plant"], f"{where}.plant")
    for key in ("model",):
        if isinstance(spec.get(key), dict):
            spec[key] = build_from(MODELS, spec[key], f"{where}.{key}")
    return build_from(PLANTS, spec, where)


def scenario_from_dict(data: dict, where: str = "") -> Scenario:
    """A :class:`~relaxmpc.Scenario` from the TOML schema of the module docstring."""
    if not isinstance(data, dict):
        raise InvalidInputError(where or "scenario", "must be a table")
    unknown = set(data) - TOP_KEYS
    if unknown:
        raise InvalidInputError(f"{where}{sorted(unknown)[0]}", f"unknown key; known: {', '.join(sorted(TOP_KEYS))}")
    horizon = _table(data, "horizon", {"prediction", "control"}, where)
    weights = _table(data, "weights", {"q", "r"}, where)
    limits = _table(data, "limits", {"v_lim", "a_lim", "input_set"}, where)
    leader = _table(data, "leader", {"gain"}, where)
    solver = _table(data, "solver", {"method", "backend", "options", "mode"}, where)
    formation = formation_from_dict(_table(data, "formation", {"kind", "leg", "apex_deg", "ahead", "n", "side",
                                                               "positions", "graph", "edges", "distances"}, where),
                                    f"{where}formation.")
    initial, headings = _initial(_table(data, "initial", {"positions", "kind", "spacing", "offset", "headings_deg"},
                                        where), formation)
    fields = dict(formation=formation, initial_positions=initial, initial_headings=headings)
    if "path" in data:
        fields["path"] = build_from(PATHS, data["path"], f"{where}path")
    for key, target in (("duration", "duration"), ("sample_time", "sample_time"), ("epsilon", "epsilon"),
                        ("name", "name"), ("strategy", "strategy")):
        if key in data:
            fields[target] = data[key]
    for table, mapping in ((horizon, {"prediction": "prediction_horizon", "control": "control_horizon"}),
                           (weights, {"q": "q", "r": "r"}),
                           (limits, {"v_lim": "v_lim", "a_lim": "a_lim", "input_set": "input_set"}),
                           (leader, {"gain": "leader_gain"})):
        for key, target in mapping.items():
            if key in table:
                fields[target] = table[key]
    if "model" in data:
        fields["model"] = build_from(MODELS, data["model"], f"{where}model")
    if "plant" in data:
        fields["plant"] = _plant(data["plant"], f"{where}plant")
    if "estimator" in data:
        fields["estimator"] = build_from(ESTIMATORS, data["estimator"], f"{where}estimator")
    if "costs" in data:
        fields["extra_costs"] = _parts(data["costs"], COSTS, f"{where}costs")
    if "constraints" in data:
        fields["extra_constraints"] = _parts(data["constraints"], CONSTRAINTS, f"{where}constraints")
    if "distributed" in data:
        fields["distributed"] = DistributedSettings.from_dict(data["distributed"], f"{where}distributed")
    if "mode" in solver:
        fields["solve_mode"] = solver["mode"]
    for key in ("method", "backend"):
        if key in solver:
            if not isinstance(solver[key], str):
                raise InvalidInputError(f"{where}solver.{key}", "must be a string")
            fields[key] = solver[key]
    if "options" in solver:
        if not isinstance(solver["options"], dict):
            raise InvalidInputError(f"{where}solver.options", "must be a table")
        fields["solver_options"] = dict(solver["options"])
    if isinstance(fields.get("strategy"), str):
        from .strategies import STRATEGIES

        STRATEGIES.lookup(fields["strategy"], f"{where}strategy")
    elif "strategy" in fields:
        raise InvalidInputError(f"{where}strategy", "must be a string")
    if fields.get("name") is not None and not isinstance(fields.get("name"), str):
        raise InvalidInputError(f"{where}name", "must be a string")
    if solver:
        from .loop import check_solver_choice  # a typo is an error naming it, before any sample runs

        check_solver_choice(fields.get("method"), fields.get("backend"), fields.get("solver_options", {}), where)
    try:
        return Scenario(**fields)
    except TypeError as exc:
        raise InvalidInputError(where or "scenario", f"bad value: {exc}") from None


def load_scenario(path: str | FilePath) -> Scenario:
    """Read a scenario TOML file (see the module docstring); errors name the key."""
    from ..io import parse_toml, read_text

    text = read_text(path, "--scenario")
    return scenario_from_dict(parse_toml(text, repr(str(path))))
