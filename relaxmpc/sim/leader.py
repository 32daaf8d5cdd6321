"""The leader's reference path and its tracking law with predicted inputs (SPEC §4)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .plant import saturate


@dataclass(frozen=True)
class SinePath:
    """``y = A sin(2 pi x / wavelength)`` from the origin towards +x, run at ``speed`` by arc
    length; the arc-length parametrization is tabulated once."""

    amplitude: float = 2.0
    wavelength: float = 20.0
    speed: float = 2.0
    length: float = 200.0
    _table: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x = np.linspace(0.0, self.length, int(self.length * 400) + 1)
        slope = self.amplitude * 2 * np.pi / self.wavelength * np.cos(2 * np.pi * x / self.wavelength)
        ds = np.sqrt(1.0 + slope**2)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(x))])
        object.__setattr__(self, "_table", (s, x))

    def _x_of_s(self, s) -> np.ndarray:
        table_s, table_x = self._table
        return np.interp(s, table_s, table_x)

    def point(self, s) -> np.ndarray:
        """Point at arc length ``s`` (shape (..., 2))."""
        x = self._x_of_s(s)
        return np.stack([x, self.amplitude * np.sin(2 * np.pi * x / self.wavelength)], axis=-1)

    def tangent(self, s) -> np.ndarray:
        """Unit tangent at arc length ``s``."""
        x = self._x_of_s(s)
        slope = self.amplitude * 2 * np.pi / self.wavelength * np.cos(2 * np.pi * x / self.wavelength)
        t = np.stack([np.ones_like(x), slope], axis=-1)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def reference(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Reference point ``r(t)`` and velocity ``v_ref(t)`` at time ``t`` (arc length speed*t)."""
        s = self.speed * np.asarray(t, dtype=float)
        return self.point(s), self.speed * self.tangent(s)

    def heading(self, t) -> float:
        """Angle of the path tangent at ``r(t)``: the x-axis of frame R."""
        tx, ty = self.tangent(self.speed * float(t))
        return float(np.arctan2(ty, tx))


@dataclass(frozen=True)
class LeaderTracker:
    """``u_L = v_ref(t) + k_p (r(t) - p_0)``, then the plant saturation (SPEC §4)."""

    path: SinePath
    gain: float = 2.0

    def command(self, t: float, leader_position: np.ndarray) -> np.ndarray:
        r, v = self.path.reference(t)
        return v + self.gain * (r - leader_position)

    def predict(self, t: float, leader_position: np.ndarray, previous_input: np.ndarray, steps: int,
                sample_time: float, v_lim: float, rate_limit: float) -> np.ndarray:
        """Roll the law and the saturation forward: the leader's inputs over the horizon (world
        frame, shape (steps, 2)); row 0 is the input the leader applies now."""
        p = np.array(leader_position, dtype=float)
        u_prev = np.array(previous_input, dtype=float)
        out = np.empty((steps, 2))
        for k in range(steps):
            u = saturate(self.command(t + k * sample_time, p), u_prev, v_lim, rate_limit)[0]
            out[k] = u
            p = p + sample_time * u
            u_prev = u
        return out
