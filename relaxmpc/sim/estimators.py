"""Estimators: what the leader knows of the fleet at each sample, handed to the problem builder.

An estimator implements ``reset(scenario)`` and ``update(t, k, measured, context) -> Estimate``,
where ``measured`` are the positions the plant reports (world frame) and ``context`` holds what
the loop knows (the inputs applied at the previous sample, the leader input that was predicted for
it, the sample time). Shipped: :class:`PerfectMeasurement` (the paper's assumption),
:class:`DelayedMeasurement` (a measurement delay of d samples) and :class:`DriftEstimator` (a
constant-disturbance estimate from measured against predicted motion: the offset-free MPC).
The loop copies the estimator at the start of each run, so runs never share its state.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..errors import InvalidInputError
from ..registry import Registry


@dataclass
class Estimate:
    """What the problem builder receives.

    Attributes
    ----------
    positions : array, shape (N, 2)
        World-frame positions the MPC starts from (m).
    states : array, shape (N, nx), or None
        Full states (headings, velocities) when the plant has more than positions.
    drift : array, shape (N, 2), or None
        Estimated constant velocity disturbance (world frame, m/s).
    info : dict
        Anything else an estimator wants to pass on (kept in the log).
    """

    positions: np.ndarray
    states: np.ndarray | None = None
    drift: np.ndarray | None = None
    info: dict = field(default_factory=dict)


class Estimator:
    """Base of the estimators (see the module docstring)."""

    def reset(self, scenario) -> None:
        """Called once before a run."""

    def update(self, t: float, k: int, measured: np.ndarray, context: dict) -> Estimate:
        """The :class:`Estimate` at sample ``k`` from the measured positions (N x 2, world frame) and
        the loop's ``context`` (previous inputs, predicted positions, sample time).
        """
        raise NotImplementedError


class PerfectMeasurement(Estimator):
    """The leader measures every position exactly and at once (the paper's assumption)."""

    def update(self, t, k, measured, context):
        return Estimate(measured[:, :2].copy(), measured.copy() if measured.shape[1] > 2 else None)


class DelayedMeasurement(Estimator):
    """Measurements arrive ``delay`` samples late: the MPC starts from the fleet as it was (the
    first measurement stands in until the delay has passed)."""

    def __init__(self, delay: int = 1, inner: Estimator | None = None):
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise InvalidInputError("estimator.delay", f"must be a non-negative integer, got {delay!r}")
        self.delay = delay
        self.inner = inner or PerfectMeasurement()
        self.buffer: deque = deque()

    def reset(self, scenario) -> None:
        self.buffer = deque(maxlen=self.delay + 1)
        self.inner.reset(scenario)

    def update(self, t, k, measured, context):
        self.buffer.append(np.array(measured))
        old = self.buffer[0]
        return self.inner.update(t, k, old, context)


class DriftEstimator(Estimator):
    """Offset-free MPC by a disturbance estimate: each robot's constant velocity disturbance is
    estimated from its measured position against the one predicted one sample earlier (from the
    previous measurement and the inputs the prediction assumed: the applied follower inputs, the
    leader's predicted input), without the disturbance:

        d̂(t) = (1 - α) d̂(t-1) + α (p(t) - p̂(t | t-1)) / Te.

    The estimate enters the problem's prediction (``MPCProblem.drift``), and the leader's own
    estimate enters the leader's roll-out (:meth:`relaxmpc.sim.leader.LeaderTracker.predict`, or any leader predictor
    whose ``predict`` takes ``drift``), so that a constant disturbance of any robot, the leader
    included, or a constant mismatch in the leader's predicted inputs, leaves no static error: the
    disturbance-model approach of offset-free MPC (not an integral state). A leader predictor
    without a ``drift`` parameter predicts the leader without its drift, and a drifting leader
    then leaves a static error (7.6e-3 m on a straight path at 0.36 m/s).
    """

    def __init__(self, gain: float = 0.5, inner: Estimator | None = None):
        if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not 0 < gain <= 1:
            raise InvalidInputError("estimator.gain", f"must be in (0, 1], got {gain!r}")
        self.gain = float(gain)
        self.inner = inner or PerfectMeasurement()
        self.drift = None

    def reset(self, scenario) -> None:
        self.drift = None
        self.inner.reset(scenario)

    def update(self, t, k, measured, context):
        estimate = self.inner.update(t, k, measured, context)
        predicted = context.get("predicted_positions")
        if predicted is not None:
            sample = (estimate.positions - predicted) / context["sample_time"]
            self.drift = sample if self.drift is None else (1 - self.gain) * self.drift + self.gain * sample
        estimate.drift = None if self.drift is None else self.drift.copy()
        return estimate


ESTIMATORS: Registry = Registry("estimator")
"""Estimators by name (scenario files build them with ``kind = NAME``)."""
ESTIMATORS.register("perfect", PerfectMeasurement)
ESTIMATORS.register("delayed", DelayedMeasurement)
ESTIMATORS.register("drift", DriftEstimator)
