"""The leader's path-tracking law and the prediction of its inputs over the horizon (SPEC §4)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .paths import Path
from .plant import saturate_row


@dataclass(frozen=True)
class LeaderTracker:
    """``u_L = v_ref(t) + k_p (r(t) - p_0)``, then the plant saturation (SPEC §4); its
    ``predict`` rolls the law forward and is the default leader predictor."""

    path: Path
    gain: float = 2.0

    def command(self, t: float, leader_position: np.ndarray) -> np.ndarray:
        """The leader's commanded input ``v_ref(t) + k_p (r(t) - p_0)`` (m/s, world frame), before
        saturation.
        """
        r, v = self.path.reference(t)
        return v + self.gain * (r - leader_position)

    def predict(self, t: float, leader_position: np.ndarray, previous_input: np.ndarray, steps: int,
                sample_time: float, v_lim: float, rate_limit: float, drift=None) -> np.ndarray:
        """The leader's inputs over the horizon (world frame, shape (steps, 2)); row 0 is the input
        it applies now. ``drift`` (m/s, world frame): the leader's estimated disturbance, which moves
        it in the roll-out as in the plant (the law then keeps commanding against it)."""
        p = np.array(leader_position, dtype=float)
        u_prev = np.array(previous_input, dtype=float)
        d = np.zeros(2) if drift is None else np.asarray(drift, dtype=float)
        out = np.empty((steps, 2))
        for k in range(steps):
            u = saturate_row(self.command(t + k * sample_time, p), u_prev, v_lim, rate_limit)
            out[k] = u
            p = p + sample_time * (u + d)
            u_prev = u
        return out


@dataclass(frozen=True)
class BiasedLeaderPredictor:
    """A leader predictor that is wrong: the MPC is told ``scale`` times the tracking law's inputs
    plus ``offset`` (world frame, m/s), while the leader itself applies the law (``actual``):
    a constant mismatch in the leader's predicted inputs."""

    tracker: LeaderTracker
    scale: float = 1.0
    offset: tuple = (0.0, 0.0)

    def predict(self, t, leader_position, previous_input, steps, sample_time, v_lim, rate_limit):
        """The true prediction scaled by ``scale`` plus ``offset`` (m/s): a leader prediction with a
        known error.
        """
        true = self.tracker.predict(t, leader_position, previous_input, steps, sample_time, v_lim, rate_limit)
        return self.scale * true + np.asarray(self.offset, dtype=float)

    def actual(self, t, leader_position, previous_input, sample_time, v_lim, rate_limit):
        """The input the leader applies now (the true law)."""
        return self.tracker.predict(t, leader_position, previous_input, 1, sample_time, v_lim, rate_limit)[0]
