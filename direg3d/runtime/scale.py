"""Online mono scale calibration: the user's hand scale, learnt from the frames seen in stereo.

One camera sees a hand's angular size, not its metric size, so the network places a mono hand
as if it were a typical hand: its distance is off by the ratio of the user's hand size to the
mean (about 6 % SD across adults), the same in every frame. Stereo results are metric. Each
time a hand is fused from two views, the network's mono predictions of that hand in the two
views are compared with the stereo result, each in its own virtual camera frame (origin at the
camera centre): the least-squares scale ``s = <m, p> / <m, m>`` about the camera centre that
maps the mono keypoints ``m`` onto the stereo ones ``p``. The median of the recent ``log s`` of
a side then scales that side's mono results about their camera centre, as a calibrated
``HandTrackerOptions.hand_size_m`` would, and with it whatever distance bias the network has
for this user's hand. A side with too few samples of its own borrows the other side's (a
user's two hands differ in size by a percent or two).
"""

from __future__ import annotations

import statistics
from collections import deque
from dataclasses import dataclass

import numpy as np

from direg3d.runtime.results import SIDES


@dataclass(frozen=True)
class MonoScaleSettings:
    """enabled: scale mono results by the online estimate (ignored where ``hand_size_m`` is
    given); window: stereo samples kept per side (two per stereo frame, one per view);
    min_samples: samples needed before the estimate is used; max_log_ratio: samples with
    ``|log s|`` above it (a mono or stereo result gone wrong) are dropped."""

    enabled: bool = True
    window: int = 300
    min_samples: int = 10
    max_log_ratio: float = 0.3

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window: expected >= 1 samples, got {self.window!r}")
        if not 1 <= self.min_samples <= self.window:
            raise ValueError(
                f"min_samples: expected in [1, window={self.window}], got {self.min_samples!r}"
            )
        if not self.max_log_ratio > 0:
            raise ValueError(f"max_log_ratio: expected > 0, got {self.max_log_ratio!r}")


def scale_about_origin(mono: np.ndarray, target: np.ndarray) -> float:
    """Least-squares ``s`` minimising ``|s * mono - target|^2``; both (K, 3) in one frame whose
    origin is the camera centre (metres). NaN where ``mono`` is all zero."""
    mono = np.asarray(mono, np.float64)
    den = float((mono * mono).sum())
    return float((mono * np.asarray(target, np.float64)).sum() / den) if den > 0 else float("nan")


class MonoScaleCalibration:
    """The per-side estimate; ``add`` from stereo frames, ``scale`` for mono ones."""

    def __init__(self, settings: MonoScaleSettings | None = None) -> None:
        self.settings = settings or MonoScaleSettings()
        self._logs = {s: deque(maxlen=self.settings.window) for s in SIDES}
        self._scales: dict[str, float | None] = {}  # scale() per side until the next sample

    def add(self, side: str, mono_virtual: np.ndarray, stereo_virtual: np.ndarray) -> bool:
        """One view of a stereo hand: its mono keypoints and the stereo keypoints (21, 3), both in
        that view's virtual camera frame. Returns whether the sample was kept."""
        return self.add_scale(side, scale_about_origin(mono_virtual, stereo_virtual))

    def add_scale(self, side: str, s: float) -> bool:
        """One view's scale (``scale_about_origin`` of its mono keypoints onto the stereo ones);
        returns whether the sample was kept."""
        if not s > 0 or abs(np.log(s)) > self.settings.max_log_ratio:
            return False
        self._logs[side].append(float(np.log(s)))
        self._scales.clear()  # a side may borrow the other's samples
        return True

    def samples(self, side: str) -> int:
        return len(self._logs[side])

    def scale(self, side: str) -> float | None:
        """exp(median log s) of ``side`` (of both sides while it has fewer than
        ``min_samples``); None while there are too few samples or calibration is disabled."""
        if not self.settings.enabled:
            return None
        if side not in self._scales:  # a median of up to `window` samples: once per sample
            self._scales[side] = self._median_scale(side)
        return self._scales[side]

    def _median_scale(self, side: str) -> float | None:
        logs = list(self._logs[side])
        if len(logs) < self.settings.min_samples:
            logs = [v for s in SIDES for v in self._logs[s]]
        if len(logs) < self.settings.min_samples:
            return None
        return float(np.exp(statistics.median(logs)))  # np.median's value, a third the time

    def reset(self) -> None:
        for d in self._logs.values():
            d.clear()
        self._scales.clear()
