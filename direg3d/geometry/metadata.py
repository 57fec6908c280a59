"""The paper's 28-D metadata vector (section 4.1) and its min-max normaliser.

Layout (DESIGN.md), in pixels of the raw image unless stated:

=========  ====================================================================
[0]        L2 distance of the box centre from the principal point
[1:5]      box corners x0, y0, x1, y1
[5]        scale ratio s = box side / 128
[6:15]     R_vc (camera -> virtual camera), row-major
[15:24]    crop intrinsics K' (K shifted by the box origin, divided by s), row-major
[24:28]    fisheye k1..k4
=========  ====================================================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from direg3d.geometry.boxes import CROP_SIZE, box_centres, check_boxes, crop_scales
from direg3d.geometry.crop import _crop_intrinsics
from direg3d.geometry.fisheye import FisheyeCamera
from direg3d.geometry.virtual_camera import _virtual_camera_rotations

METADATA_DIM = 28
#: Stereo extrinsics between two virtual cameras: R_ab row-major, then t_ab in metres.
STEREO_DIM = 12

SLICE_CENTRE_DISTANCE = slice(0, 1)
SLICE_BOX = slice(1, 5)
SLICE_SCALE = slice(5, 6)
SLICE_R_VC = slice(6, 15)
SLICE_K_CROP = slice(15, 24)
SLICE_DISTORTION = slice(24, 28)


def metadata_vectors(
    camera: FisheyeCamera,
    boxes: np.ndarray,
    rotations: np.ndarray | None = None,
    size: int = CROP_SIZE,
) -> np.ndarray:
    """Raw (unnormalised) metadata (N, 28), float64, for square boxes (N, 4) in ``camera``.

    ``rotations`` (N, 3, 3) may pass R_vc when the caller already has it.
    """
    boxes = check_boxes(boxes, square=True)
    n = boxes.shape[0]
    if rotations is None:
        rotations = _virtual_camera_rotations(camera, boxes)
    out = np.empty((n, METADATA_DIM))
    centre = box_centres(boxes)
    out[:, 0] = np.hypot(centre[:, 0] - camera.cx, centre[:, 1] - camera.cy)
    out[:, SLICE_BOX] = boxes
    out[:, 5] = crop_scales(boxes, size)
    out[:, SLICE_R_VC] = rotations.reshape(n, 9)
    out[:, SLICE_K_CROP] = _crop_intrinsics(camera, boxes, size).reshape(n, 9)
    out[:, SLICE_DISTORTION] = camera.distortion
    return out


def metadata_vector(camera: FisheyeCamera, box: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """Raw metadata (28,) of one square box (4,)."""
    return metadata_vectors(camera, np.asarray(box, dtype=np.float64)[None], size=size)[0]


@dataclass(frozen=True, eq=False)
class MetadataNormalizer:
    """Min-max normalisation of metadata to [-1, 1] with training-data statistics.

    A dimension whose training range is zero (k1..k4 of a single-lens data set, say) maps to 0.
    Values outside the training range are extrapolated, not clipped: the network sees how far
    out of distribution a new rig is.

    Parameters
    ----------
    minimum, maximum : np.ndarray, shape (D,), float64
    """

    minimum: np.ndarray
    maximum: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.minimum, dtype=np.float64)
        hi = np.asarray(self.maximum, dtype=np.float64)
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(
                f"minimum, maximum: expected two arrays of shape (D,), got {lo.shape}, {hi.shape}"
            )
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi < lo).any():
            raise ValueError("minimum, maximum: expected finite values with maximum >= minimum")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "minimum", lo)
        object.__setattr__(self, "maximum", hi)

    @property
    def dim(self) -> int:
        return int(self.minimum.shape[0])

    @classmethod
    def fit(cls, values: np.ndarray) -> MetadataNormalizer:
        """Statistics of raw vectors (N, D)."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[0] == 0:
            raise ValueError(f"values: expected shape (N, D) with N > 0, got {values.shape}")
        return cls(values.min(axis=0), values.max(axis=0))

    def scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """(a, b) with normalised = a * raw + b, shape (D,) each (for folding into a graph)."""
        span = self.maximum - self.minimum
        a = np.where(span > 0, 2.0 / np.where(span > 0, span, 1.0), 0.0)
        b = np.where(span > 0, -1.0 - a * self.minimum, 0.0)
        return a, b

    def __call__(self, values: np.ndarray) -> np.ndarray:
        """Normalise raw vectors (..., D) to [-1, 1] over the training range."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape[-1] != self.dim:
            raise ValueError(f"values: expected shape (..., {self.dim}), got {values.shape}")
        a, b = self.scale_offset()
        return values * a + b

    def to_dict(self) -> dict:
        return {"minimum": self.minimum.tolist(), "maximum": self.maximum.tolist()}

    @classmethod
    def from_dict(cls, data: dict, source: str = "normaliser") -> MetadataNormalizer:
        try:
            return cls(np.asarray(data["minimum"], float), np.asarray(data["maximum"], float))
        except KeyError as exc:
            raise ValueError(f"{source}: missing key {exc.args[0]!r}") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> MetadataNormalizer:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read a normaliser: {exc}") from None
        return cls.from_dict(data, str(path))
