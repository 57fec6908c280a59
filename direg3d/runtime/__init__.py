"""The on-device runtime: NumPy, OpenCV and onnxruntime only (never torch)."""

from direg3d.geometry.ray_fusion import RayFusionSettings
from direg3d.runtime.budget import BudgetSettings, LatencyBudget
from direg3d.runtime.filters import OneEuroFilter, OneEuroSettings
from direg3d.runtime.results import (
    Detection,
    FrameTimings,
    Handedness,
    HandResult,
    HandTrackerResult,
    Skip,
    SkipReason,
)
from direg3d.runtime.scale import MonoScaleCalibration, MonoScaleSettings
from direg3d.runtime.session import ModelSession
from direg3d.runtime.tracker import HandTracker, HandTrackerOptions

__all__ = [
    "BudgetSettings",
    "Detection",
    "FrameTimings",
    "HandResult",
    "Handedness",
    "HandTracker",
    "HandTrackerOptions",
    "HandTrackerResult",
    "LatencyBudget",
    "ModelSession",
    "MonoScaleCalibration",
    "MonoScaleSettings",
    "OneEuroFilter",
    "OneEuroSettings",
    "RayFusionSettings",
    "Skip",
    "SkipReason",
]
