"""Constant-position Kalman filter that steadies the grasp point over consecutive frames of one plant."""

from __future__ import annotations

import numpy as np

__all__ = ["PointFilter"]


class PointFilter:
    """x_k = x_{k-1} + w (process noise q); z_k = x_k + v (measurement noise r); per axis, metres."""

    def __init__(self, process_noise_m: float, measurement_noise_m: float) -> None:
        self.q = process_noise_m**2
        self.r = measurement_noise_m**2
        self.key: str | None = None
        self.x: np.ndarray | None = None
        self.p = 0.0

    def reset(self) -> None:
        self.key, self.x, self.p = None, None, 0.0

    def update(self, key: str, measurement_m: np.ndarray) -> np.ndarray:
        """Smoothed point for this frame; a new `key` (another plant) starts afresh."""
        z = np.asarray(measurement_m, np.float64)
        if key != self.key or self.x is None:
            self.key, self.x, self.p = key, z.copy(), self.r
            return z.copy()
        p_pred = self.p + self.q
        gain = p_pred / (p_pred + self.r)
        self.x = self.x + gain * (z - self.x)
        self.p = (1.0 - gain) * p_pred
        return self.x.copy()
