"""The robots' plant: single integrators with rate-then-magnitude input saturation (SPEC §1)."""

from __future__ import annotations

import numpy as np


def saturate(commanded: np.ndarray, previous: np.ndarray, v_lim: float, rate_limit: float) -> np.ndarray:
    """Saturate commanded inputs row by row (one robot per row, SPEC §1).

    First the change from ``previous`` is scaled down to norm ``rate_limit`` (= a_lim * Te),
    then the input itself to norm ``v_lim``.
    """
    commanded = np.atleast_2d(np.asarray(commanded, dtype=float))
    previous = np.atleast_2d(np.asarray(previous, dtype=float))
    change = commanded - previous
    norm = np.linalg.norm(change, axis=1, keepdims=True)
    change = change * np.minimum(1.0, rate_limit / np.maximum(norm, 1e-300))
    u = previous + change
    norm = np.linalg.norm(u, axis=1, keepdims=True)
    return u * np.minimum(1.0, v_lim / np.maximum(norm, 1e-300))


def step(positions: np.ndarray, inputs: np.ndarray, sample_time: float) -> np.ndarray:
    """``p(k+1) = p(k) + Te u(k)``."""
    return positions + sample_time * inputs
