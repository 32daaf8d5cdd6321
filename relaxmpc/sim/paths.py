"""Reference paths for the leader, run at constant speed by arc length.

A path provides ``point(s)`` and ``tangent(s)`` for arc lengths s (arrays allowed) and a
``speed``; :class:`Path` derives the reference ``r(t)`` at arc length ``speed * t``, its velocity and
the heading of frame R. Shipped: :class:`SinePath` (SPEC §4), :class:`StraightPath`,
:class:`CirclePath` and :class:`PolylinePath` (waypoints); more through :data:`~relaxmpc.PATHS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..checks import array, number, positive
from ..errors import InvalidInputError
from ..registry import Registry


class Path:
    """Base of a reference path: subclasses implement ``point`` and ``tangent``, and
    carry ``speed`` (m/s along the path)."""

    speed: float = 2.0

    def point(self, s) -> np.ndarray:
        """Point at arc length ``s`` (shape (..., 2))."""
        raise NotImplementedError

    def tangent(self, s) -> np.ndarray:
        """Unit tangent at arc length ``s`` (shape (..., 2))."""
        raise NotImplementedError

    def reference(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Reference point ``r(t)`` and velocity ``v_ref(t)`` at time ``t`` (arc length speed*t)."""
        s = self.speed * np.asarray(t, dtype=float)
        return self.point(s), self.speed * self.tangent(s)

    def heading(self, t) -> float:
        """Angle of the path tangent at ``r(t)``: the x-axis of frame R."""
        tx, ty = self.tangent(self.speed * float(t))
        return float(np.arctan2(ty, tx))


@dataclass(frozen=True)
class SinePath(Path):
    """``y = A sin(2 pi x / wavelength)`` from the origin towards +x (SPEC §4); the arc-length
    parametrization is tabulated once."""

    amplitude: float = 2.0
    wavelength: float = 20.0
    speed: float = 2.0
    length: float = 200.0
    _table: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not np.isfinite(number("path.amplitude", self.amplitude)):
            raise InvalidInputError("path.amplitude", f"must be a finite number, got {self.amplitude!r}")
        for name in ("wavelength", "speed", "length"):
            positive(f"path.{name}", getattr(self, name))
        if self.length > 1e5:
            raise InvalidInputError("path.length", f"must be at most 1e5 m, got {self.length!r}")
        x = np.linspace(0.0, self.length, int(self.length * 400) + 1)
        slope = self.amplitude * 2 * np.pi / self.wavelength * np.cos(2 * np.pi * x / self.wavelength)
        ds = np.sqrt(1.0 + slope**2)
        s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]) * np.diff(x))])
        object.__setattr__(self, "_table", (s, x))

    def _x_of_s(self, s) -> np.ndarray:
        table_s, table_x = self._table
        return np.interp(s, table_s, table_x)

    def point(self, s) -> np.ndarray:
        x = self._x_of_s(s)
        return np.stack([x, self.amplitude * np.sin(2 * np.pi * x / self.wavelength)], axis=-1)

    def tangent(self, s) -> np.ndarray:
        x = self._x_of_s(s)
        slope = self.amplitude * 2 * np.pi / self.wavelength * np.cos(2 * np.pi * x / self.wavelength)
        t = np.stack([np.ones_like(x), slope], axis=-1)
        return t / np.linalg.norm(t, axis=-1, keepdims=True)

    def reference(self, t):
        if np.ndim(t):
            return super().reference(t)
        # one time: the same arithmetic as point() and tangent() without the array machinery
        # (the leader's prediction calls this Np times per sample)
        s = self.speed * float(t)
        table_s, table_x = self._table
        x = np.interp(s, table_s, table_x)
        y = self.amplitude * np.sin(2 * np.pi * x / self.wavelength)
        slope = self.amplitude * 2 * np.pi / self.wavelength * np.cos(2 * np.pi * x / self.wavelength)
        norm = np.sqrt(1.0 + slope * slope)
        return np.array([x, y]), self.speed * np.array([1.0 / norm, slope / norm])


@dataclass(frozen=True)
class StraightPath(Path):
    """A straight line from ``start`` along ``heading_deg``."""

    heading_deg: float = 0.0
    speed: float = 2.0
    start: tuple = (0.0, 0.0)

    def __post_init__(self) -> None:
        positive("path.speed", self.speed)
        if not np.isfinite(number("path.heading_deg", self.heading_deg)):
            raise InvalidInputError("path.heading_deg", f"must be a finite number, got {self.heading_deg!r}")
        array("path.start", self.start, (2,))

    def _direction(self) -> np.ndarray:
        a = np.deg2rad(self.heading_deg)
        return np.array([np.cos(a), np.sin(a)])

    def point(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return np.asarray(self.start, float) + s[..., None] * self._direction()

    def tangent(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        return np.broadcast_to(self._direction(), s.shape + (2,)).copy()


@dataclass(frozen=True)
class CirclePath(Path):
    """A circle of ``radius`` through the origin, heading +x at the start, turning left
    (counter-clockwise) unless ``clockwise``."""

    radius: float = 10.0
    speed: float = 2.0
    clockwise: bool = False

    def __post_init__(self) -> None:
        positive("path.radius", self.radius)
        positive("path.speed", self.speed)

    def point(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        sign = -1.0 if self.clockwise else 1.0
        a = s / self.radius
        return np.stack([self.radius * np.sin(a), sign * self.radius * (1.0 - np.cos(a))], axis=-1)

    def tangent(self, s) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        sign = -1.0 if self.clockwise else 1.0
        a = s / self.radius
        return np.stack([np.cos(a), sign * np.sin(a)], axis=-1)


@dataclass(frozen=True)
class PolylinePath(Path):
    """Straight segments through ``waypoints`` (at least two, consecutive ones distinct); the
    heading jumps at each corner, and the path continues straight beyond the last waypoint."""

    waypoints: tuple = ((0.0, 0.0), (10.0, 0.0), (10.0, 10.0))
    speed: float = 2.0

    def __post_init__(self) -> None:
        positive("path.speed", self.speed)
        try:
            W = np.asarray(self.waypoints, dtype=float)
        except (TypeError, ValueError):
            raise InvalidInputError("path.waypoints", "must be a list of [x, y] points") from None
        if W.ndim != 2 or W.shape[1] != 2 or len(W) < 2 or not np.all(np.isfinite(W)):
            raise InvalidInputError("path.waypoints", "needs at least two finite [x, y] points")
        seg = np.linalg.norm(np.diff(W, axis=0), axis=1)
        if np.any(seg <= 0):
            raise InvalidInputError("path.waypoints", "consecutive waypoints must differ")
        object.__setattr__(self, "waypoints", tuple(map(tuple, W.tolist())))
        object.__setattr__(self, "_cumulative", np.concatenate([[0.0], np.cumsum(seg)]))

    def _segment(self, s):
        s = np.asarray(s, dtype=float)
        W = np.asarray(self.waypoints)
        index = np.clip(np.searchsorted(self._cumulative, s, side="right") - 1, 0, len(W) - 2)
        return s, W, index

    def point(self, s) -> np.ndarray:
        s, W, i = self._segment(s)
        direction = self.tangent(s)
        return W[i] + (s - self._cumulative[i])[..., None] * direction

    def tangent(self, s) -> np.ndarray:
        s, W, i = self._segment(s)
        d = W[i + 1] - W[i]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


PATHS: Registry = Registry("path")
"""Reference paths by name (scenario files build them with ``kind = NAME``)."""
PATHS.register("sine", SinePath)
PATHS.register("line", StraightPath)
PATHS.register("circle", CirclePath)
PATHS.register("polyline", PolylinePath)
