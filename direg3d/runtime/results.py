"""Typed inputs and outputs of the runtime (frozen dataclasses)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np


class Handedness(str, Enum):
    """A hand's side; its values are the strings ``Detection.side`` and ``HandResult.side``
    take (``Handedness.LEFT == "left"``)."""

    RIGHT = "right"
    LEFT = "left"


#: the hand sides, as ``Detection.side`` and ``HandResult.side`` name them
SIDES = tuple(h.value for h in Handedness)


class SkipReason(str, Enum):
    """Why a box was not tracked, for an app to branch on."""

    BAD_BOX = "bad_box"  # not 4 finite numbers
    DEGENERATE_BOX = "degenerate_box"  # x1 <= x0 or y1 <= y0
    OFF_IMAGE = "off_image"  # entirely outside the image
    OUTSIDE_LENS = "outside_lens"  # centred past the lens' valid angle: no virtual camera
    NO_FRAME = "no_frame"  # its camera's frame was not given
    DUPLICATE = "duplicate"  # another box of the same hand in the same camera scored higher


class Skip(str):
    """One skipped box: reads as its message (a ``str``) and carries a typed ``reason``, the
    ``detection`` index (None for a box predicted from the last frame), ``camera`` and
    ``side``."""

    reason: SkipReason
    detection: int | None
    camera: str
    side: str

    def __new__(
        cls, message: str, reason: SkipReason, detection: int | None, camera: str, side: str
    ) -> Skip:
        obj = super().__new__(cls, message)
        obj.reason, obj.detection, obj.camera, obj.side = reason, detection, camera, side
        return obj


@dataclass(frozen=True)
class Detection:
    """A hand detector's box in one camera's raw image.

    camera: rig camera name; side: "left" or "right"; box: (x0, y0, x1, y1) pixels; score in
    [0, 1] (higher is better: with more than four detections the four best are used).
    """

    camera: str
    side: str
    box: tuple[float, float, float, float]
    score: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.camera, str):
            raise ValueError(f"camera: expected a rig camera name, got {self.camera!r}")
        if self.side not in SIDES:
            raise ValueError(f"side: expected 'left' or 'right', got {self.side!r}")
        try:
            box = np.asarray(self.box, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"box: expected 4 numbers (x0, y0, x1, y1), got {self.box!r}"
            ) from None
        if box.shape != (4,):
            raise ValueError(f"box: expected 4 numbers (x0, y0, x1, y1), got {self.box!r}")
        score = self.score
        if isinstance(score, bool) or not isinstance(score, (int, float, np.number)):
            raise ValueError(f"score: expected a number in [0, 1], got {score!r}")
        if not 0.0 <= float(score) <= 1.0:
            raise ValueError(f"score: expected a number in [0, 1], got {score!r}")


@dataclass(frozen=True)
class FrameTimings:
    """Milliseconds per stage of one ``track`` call."""

    preprocess_ms: float = 0.0
    inference_ms: float = 0.0
    postprocess_ms: float = 0.0
    total_ms: float = 0.0
    rolling_p50_ms: float = 0.0
    rolling_p99_ms: float = 0.0
    budget_ms: float = 0.0
    shed_level: int = 0  # the latency budget's level this frame ran at (runtime/budget.py)
    detector_ms: float = 0.0  # the built-in detector (0 on frames it did not run)
    crops: int = 0  # crops the hand model ran on (0: it did not run)


@dataclass(frozen=True, eq=False)
class HandResult:
    """One tracked hand, rig frame, metres.

    keypoints (21, 3) in DESIGN.md's order; vertices (V, 3); confidence (21,) in (0, 1] from
    the predicted variance; pose (45,) and shape (10,) of the hand model (a left hand's are
    those of the right hand it mirrors); global_rotation (3, 3) the hand frame in the rig frame
    (for a left hand, of the mirrored right hand, with the mirror applied: det = -1);
    views: camera names whose crops were used (two: fused by the stereo head); from_detection:
    a crop came from a box (passed or the built-in detector's) rather than from the last frame's
    hand; from_detector: from the built-in detector's box; mono_scale: the
    factor a mono result was scaled by about its camera centre (``HandTracker.mono_scale``; 1
    for stereo results and uncalibrated mono ones). occluded: the hand is under the other one
    in every camera the detector looked at, and this is its last seen result held
    (``DetectorOptions.hold_occluded``), not a new estimate.
    """

    side: str
    keypoints: np.ndarray
    vertices: np.ndarray
    confidence: np.ndarray
    pose: np.ndarray
    shape: np.ndarray
    global_rotation: np.ndarray
    views: tuple[str, ...]
    stereo: bool
    from_detection: bool = True
    mono_scale: float = 1.0
    from_detector: bool = False
    occluded: bool = False

    def __post_init__(self) -> None:
        # read-only copies: the tracker keeps the result to predict the next frame's boxes, so
        # an app editing one in place must not move the track
        for name in ("keypoints", "vertices", "confidence", "pose", "shape", "global_rotation"):
            a = np.array(getattr(self, name), dtype=np.float64)
            a.setflags(write=False)
            object.__setattr__(self, name, a)


@dataclass(frozen=True, eq=False)
class HandTrackerResult:
    """All hands of one frame, the frame's timings, and what was skipped and why
    (:class:`Skip`: a message with a typed reason); ``detections``: the built-in detector's
    boxes of this frame, ``detector_cameras``: the cameras it looked at (none: it did not run,
    ``HandTrackerOptions.detector``)."""

    timestamp: float
    hands: tuple[HandResult, ...]
    timings: FrameTimings
    skipped: tuple[str, ...] = field(default_factory=tuple)
    detections: tuple[Detection, ...] = field(default_factory=tuple)
    detector_cameras: tuple[str, ...] = field(default_factory=tuple)

    @property
    def detector_ran(self) -> bool:
        return bool(self.detector_cameras)

    def hand(self, side: str) -> HandResult | None:
        for h in self.hands:
            if h.side == side:
                return h
        return None
