"""The problem template: everything of an MPC problem but the data measured at a sample (the
horizons, the sample time, the weights, the limits, the prediction model and the extra parts).
The defaults of SPEC §3-4 live here and nowhere else; the problem classes, the closed-loop
scenario and the configuration files all read them from :data:`DEFAULTS`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..checks import positive
from ..errors import InvalidInputError
from .constraints import INPUT_SETS


@dataclass(frozen=True)
class ProblemTemplate:
    """The part of an MPC problem a closed loop keeps from one sample to the next.

    Attributes
    ----------
    prediction_horizon : int
        Np, the prediction horizon (steps).
    control_horizon : int
        Nc <= Np, the control horizon (steps; inputs held beyond Nc).
    sample_time : float
        Te (s).
    q : float
        Tracking weight (SPEC §3).
    r : float
        Input-rate weight (SPEC §3).
    v_lim : float
        Input magnitude limit (m/s).
    a_lim : float
        Input rate limit (m/s²); per step ``a_lim * sample_time``.
    input_set : {"box", "norm"}
        Componentwise limits (the paper's) or per-robot Euclidean norms.
    model : Model, optional
        The followers' prediction model (default: the single integrator).
    input_limits : InputLimits, optional
        Replaces the limits built from v_lim, a_lim and input_set: other bounds per input
        component (the same for every follower), e.g. a unicycle's speed and turn rate.
    extra_costs : tuple of CostTerm
        Terms added to every problem built from the template.
    extra_constraints : tuple of Constraint
        Constraints added to every problem built from the template.
    """

    prediction_horizon: int = 20
    control_horizon: int = 4
    sample_time: float = 0.05
    q: float = 1.0
    r: float = 0.05
    v_lim: float = 5.0
    a_lim: float = 15.0
    input_set: str = "box"
    model: object | None = None
    input_limits: object | None = None
    extra_costs: tuple = field(default=())
    extra_constraints: tuple = field(default=())

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("prediction_horizon", positive("horizon.prediction", self.prediction_horizon, integer=True))
        set_("control_horizon", positive("horizon.control", self.control_horizon, integer=True))
        if self.control_horizon > self.prediction_horizon:
            raise InvalidInputError("horizon.control", f"Nc = {self.control_horizon} exceeds Np = "
                                                       f"{self.prediction_horizon}")
        for name, where in (("sample_time", "sample_time"), ("q", "weights.q"), ("r", "weights.r"),
                            ("v_lim", "limits.v_lim"), ("a_lim", "limits.a_lim")):
            set_(name, positive(where, getattr(self, name)))
        if self.input_set not in INPUT_SETS:
            raise InvalidInputError("limits.input_set", f"must be one of {', '.join(INPUT_SETS)}, got "
                                                        f"{self.input_set!r}"[:120])
        set_("extra_costs", tuple(self.extra_costs))
        set_("extra_constraints", tuple(self.extra_constraints))

    @property
    def rate_limit(self) -> float:
        """The input change allowed per step, ``a_lim * sample_time`` (m/s)."""
        return self.a_lim * self.sample_time

    def replace(self, **changes) -> ProblemTemplate:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def problem_fields(self) -> dict:
        """The keyword arguments of the formation problems (:class:`~relaxmpc.DistanceMPC`, ...)
        this template gives."""
        data = dict(prediction_horizon=self.prediction_horizon, control_horizon=self.control_horizon,
                    sample_time=self.sample_time, q=self.q, r=self.r, v_lim=self.v_lim, a_lim=self.a_lim,
                    input_set=self.input_set, extra_costs=self.extra_costs, extra_constraints=self.extra_constraints)
        if self.model is not None:
            data["model"] = self.model
        if self.input_limits is not None:
            data["input_limits_override"] = self.input_limits
        return data


FIELDS = tuple(f.name for f in dataclasses.fields(ProblemTemplate))
DEFAULTS = ProblemTemplate()
"""The SPEC defaults (Table I): Np = 20, Nc = 4, Te = 0.05 s, q = 1, r = 0.05, v_lim = 5 m/s,
a_lim = 15 m/s², box limits."""
