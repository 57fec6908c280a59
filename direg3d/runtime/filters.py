"""One Euro filter (Casiez, Roussel and Vogel, CHI 2012) for keypoint trajectories.

x_hat = a x + (1 - a) x_hat_prev, with a = 1 / (1 + tau / dt), tau = 1 / (2 pi f_c) and the
cutoff f_c = min_cutoff + beta |dx/dt|: slow motion is smoothed hard (jitter removed), fast
motion follows with little lag. Defaults for hand keypoints in metres at 30-90 Hz:
min_cutoff 1.5 Hz removes jitter of a resting hand; beta 20 s/m raises the cutoff to 21.5 Hz
at 1 m/s (a quick reach), so fast motion lags by under 10 ms; derivative cutoff 1 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OneEuroSettings:
    min_cutoff_hz: float = 1.5
    beta: float = 20.0
    derivative_cutoff_hz: float = 1.0
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("min_cutoff_hz", "derivative_cutoff_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        for name in ("min_cutoff_hz", "derivative_cutoff_hz", "beta"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number, got {getattr(self, name)!r}")
        if not self.beta >= 0:
            raise ValueError(f"beta: expected >= 0, got {self.beta!r}")


def _alpha(cutoff: np.ndarray | float, dt: float) -> np.ndarray | float:
    tau = 1.0 / (2.0 * math.pi * cutoff)
    return 1.0 / (1.0 + tau / dt)


class OneEuroFilter:
    """Filters arrays of a fixed shape (e.g. keypoints (21, 3)) sample by sample."""

    def __init__(self, settings: OneEuroSettings) -> None:
        self.settings = settings
        self.reset()

    def reset(self) -> None:
        self._x: np.ndarray | None = None
        self._dx: np.ndarray | None = None
        self._t: float | None = None

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        if not self.settings.enabled:
            return x
        if self._x is None or self._t is None or t <= self._t:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), t
            return x
        s = self.settings
        dt = t - self._t
        dx = (x - self._x) / dt
        a_d = _alpha(s.derivative_cutoff_hz, dt)
        self._dx = a_d * dx + (1 - a_d) * self._dx
        speed = np.linalg.norm(self._dx, axis=-1, keepdims=True)
        a = _alpha(s.min_cutoff_hz + s.beta * speed, dt)
        self._x = a * x + (1 - a) * self._x
        self._t = t
        return self._x.copy()
