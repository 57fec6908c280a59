"""Latency budgeting: rolling percentiles of the frame time and what to shed when over budget.

Policy (documented in docs/ARCHITECTURE.md). Shed levels, each cheaper than the last:

0. everything: up to four crops, stereo fusion where both cameras see a hand;
1. no stereo head: each hand from its single best view (higher detector score), at most two
   crops;
2. one hand: only the best-scoring hand.

The level rises by one when the rolling p99 over the last ``window`` frames exceeds the budget
and falls by one when the p99 is below ``recover_fraction`` of the budget, each at most once per
``hold`` frames so that the level does not flap. The window restarts on every change, because
the old timings describe another workload, and the p99 is judged only on a full window: of
fewer frames (nearest rank: 100 or fewer) it is their maximum, which one frame that starts a
track (the side check's runs, about 1.7x a tracked frame) sets. Judged on the first 60 frames,
a budget that the tracked frames met with room (p99 13-15 ms against 18 ms, the 2-core AVX2
AMD EPYC) shed 127 and 180 of 1,200 frames for 2.1-2.3 mm of MKPE (``docs/experiments.md``).
"""

from __future__ import annotations

import warnings
from collections import deque
from dataclasses import dataclass

import numpy as np

MAX_SHED_LEVEL = 2


@dataclass(frozen=True)
class BudgetSettings:
    budget_ms: float = 9.0
    window: int = 120
    hold: int = 60
    recover_fraction: float = 0.7
    enabled: bool = True

    def __post_init__(self) -> None:
        if not self.budget_ms > 0:
            raise ValueError(f"budget_ms: expected > 0, got {self.budget_ms!r}")
        if not isinstance(self.hold, int) or isinstance(self.hold, bool) or self.hold < 1:
            raise ValueError(f"hold: expected a whole number of frames >= 1, got {self.hold!r}")
        if not isinstance(self.window, int) or isinstance(self.window, bool):
            raise ValueError(f"window: expected a whole number of frames, got {self.window!r}")
        if self.window < 10:
            raise ValueError(f"window: expected >= 10 frames, got {self.window!r}")
        if not 0 < self.recover_fraction < 1:
            raise ValueError(f"recover_fraction: expected in (0, 1), got {self.recover_fraction!r}")


class LatencyBudget:
    def __init__(self, settings: BudgetSettings) -> None:
        self.settings = settings
        self.times: deque[float] = deque(maxlen=settings.window)
        self.level = 0
        self._since_change = 0
        self._warned = False

    def percentiles(self) -> tuple[float, float]:
        """(p50, p99) of the window, nearest rank (a sort of <= window floats: microseconds)."""
        if not self.times:
            return 0.0, 0.0
        ordered = sorted(self.times)
        n = len(ordered)
        return ordered[(n - 1) // 2], ordered[min(n - 1, int(np.ceil(0.99 * n)) - 1)]

    def update(self, total_ms: float, worked: bool) -> None:
        """Record a frame that ran inference (``worked``); frames without hands say nothing."""
        if not worked:
            return
        s = self.settings
        self.times.append(total_ms)
        self._since_change += 1
        if not s.enabled or len(self.times) < s.window or self._since_change < s.hold:
            return
        _, p99 = self.percentiles()
        if p99 > s.budget_ms and self.level < MAX_SHED_LEVEL:
            if not self._warned:  # once per tracker: shedding costs accuracy
                self._warned = True
                warnings.warn(
                    f"latency budget: the last {len(self.times)} frames' p99 {p99:.1f} ms is "
                    f"over budget_ms {s.budget_ms:g}, so the tracker sheds work (level "
                    f"{self.level + 1}: no stereo head and no detector refresh while tracked; "
                    "much less accurate). Set BudgetSettings(budget_ms=...) to your app's frame "
                    "budget, or enabled=False.",
                    RuntimeWarning,
                    stacklevel=4,
                )
            self._change(self.level + 1)
        elif p99 < s.recover_fraction * s.budget_ms and self.level > 0:
            self._change(self.level - 1)

    def _change(self, level: int) -> None:
        self.level = level
        self._since_change = 0
        self.times.clear()
