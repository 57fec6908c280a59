"""Square crops of the raw fisheye image and the maps between camera, crop and virtual camera.

DESIGN.md: a point's pixel in the crop is ((u - x0) / s, (v - y0) / s) with s = side / 128, so
the crop image is itself a fisheye camera with K' = K shifted by the box origin and divided by
s (same k1..k4). Crop pixel (i, j) samples the raw image at (x0 + s i, y0 + s j).

Left hands are cropped from the image mirrored about the vertical line through the principal
point (u -> 2 cx - u). The mirror is folded into the same affine map, so a mirrored crop is one
``cv2.warpAffine`` and exactly the crop of the mirrored image at the mirrored box.
"""

from __future__ import annotations

import cv2
import numpy as np

from direg3d.geometry.boxes import CROP_SIZE, check_boxes, crop_scales
from direg3d.geometry.fisheye import FisheyeCamera


def crop_affines(
    boxes: np.ndarray, cx: float, mirror: np.ndarray | None = None, size: int = CROP_SIZE
) -> np.ndarray:
    """Affine maps (N, 2, 3) from raw-image pixels to crop pixels.

    Parameters
    ----------
    boxes : np.ndarray, shape (N, 4)
        Square boxes in the (already mirrored, where ``mirror``) image, pixels.
    cx : float
        Principal point x of the raw camera, pixels (the mirror axis).
    mirror : np.ndarray of bool, shape (N,), optional
        Which crops are of mirrored (left) hands.
    """
    return _crop_affines(check_boxes(boxes, square=True), cx, mirror, size)


def _crop_affines(boxes: np.ndarray, cx: float, mirror: np.ndarray | None, size: int) -> np.ndarray:
    n = boxes.shape[0]
    s = crop_scales(boxes, size)
    mirror = np.zeros(n, bool) if mirror is None else np.asarray(mirror, bool).reshape(n)
    sign = np.where(mirror, -1.0, 1.0)
    # u_c = (sign * (u - cx) + cx - x0) / s  (sign = -1 applies u -> 2 cx - u first)
    out = np.zeros((n, 2, 3))
    out[:, 0, 0] = sign / s
    out[:, 0, 2] = (cx - sign * cx - boxes[:, 0]) / s
    out[:, 1, 1] = 1.0 / s
    out[:, 1, 2] = -boxes[:, 1] / s
    return out


def crop_images(
    image: np.ndarray,
    boxes: np.ndarray,
    cx: float,
    mirror: np.ndarray | None = None,
    size: int = CROP_SIZE,
    out: np.ndarray | None = None,
    interpolation: int = cv2.INTER_LINEAR,
) -> np.ndarray:
    """Crops (N, size, size) uint8 of a grayscale image for square boxes (N, 4).

    Parts of a box outside the image are padded with 0, never rejected. ``out`` (N, size, size)
    uint8 may be given to write into a preallocated buffer (the runtime's batch).
    """
    if image.ndim != 2:
        raise ValueError(f"image: expected a grayscale image (H, W), got shape {image.shape}")
    affines = crop_affines(boxes, cx, mirror, size)
    n = affines.shape[0]
    if out is None:
        out = np.empty((n, size, size), dtype=image.dtype)
    elif out.shape[0] < n or out.shape[1:] != (size, size) or out.dtype != image.dtype:
        raise ValueError(
            f"out: expected an array ({n}, {size}, {size}) of {image.dtype}, got "
            f"{out.shape} of {out.dtype}"
        )
    for i in range(n):
        cv2.warpAffine(
            image,
            affines[i],
            (size, size),
            dst=out[i],
            flags=interpolation,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    return out[:n]


def crop_intrinsics(camera: FisheyeCamera, boxes: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """K' (N, 3, 3) of each crop: K shifted by the box origin and divided by the scale."""
    return _crop_intrinsics(camera, check_boxes(boxes, square=True), size)


def _crop_intrinsics(camera: FisheyeCamera, boxes: np.ndarray, size: int) -> np.ndarray:
    s = crop_scales(boxes, size)
    out = np.zeros((boxes.shape[0], 3, 3))
    out[:, 0, 0] = camera.fx / s
    out[:, 1, 1] = camera.fy / s
    out[:, 0, 2] = (camera.cx - boxes[:, 0]) / s
    out[:, 1, 2] = (camera.cy - boxes[:, 1]) / s
    out[:, 2, 2] = 1.0
    return out


def crop_camera(camera: FisheyeCamera, box: np.ndarray, size: int = CROP_SIZE) -> FisheyeCamera:
    """The fisheye camera of one crop image (intrinsics K', same lens, size x size pixels)."""
    kp = crop_intrinsics(camera, box, size)[0]
    return camera.with_intrinsics(kp[0, 0], kp[1, 1], kp[0, 2], kp[1, 2], size, size)


def image_to_crop_pixels(
    boxes: np.ndarray, pixels: np.ndarray, size: int = CROP_SIZE
) -> np.ndarray:
    """Raw-image pixels (N, P, 2) -> crop pixels (N, P, 2) for square boxes (N, 4)."""
    boxes = check_boxes(boxes, square=True)
    s = crop_scales(boxes, size)
    return (np.asarray(pixels, dtype=np.float64) - boxes[:, None, :2]) / s[:, None, None]


def crop_to_image_pixels(
    boxes: np.ndarray, pixels: np.ndarray, size: int = CROP_SIZE
) -> np.ndarray:
    """Crop pixels (N, P, 2) -> raw-image pixels (N, P, 2)."""
    boxes = check_boxes(boxes, square=True)
    s = crop_scales(boxes, size)
    return np.asarray(pixels, dtype=np.float64) * s[:, None, None] + boxes[:, None, :2]


def camera_to_crop_pixels(
    camera: FisheyeCamera, boxes: np.ndarray, points: np.ndarray, size: int = CROP_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, P, 3) -> pixels (N, P, 2) in crop n, and a validity mask (N, P)."""
    pixels, valid = camera.project(points)
    return image_to_crop_pixels(boxes, pixels, size), valid


def crop_pixels_to_camera_rays(
    camera: FisheyeCamera, boxes: np.ndarray, pixels: np.ndarray, size: int = CROP_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Crop pixels (N, P, 2) -> unit rays (N, P, 3) in the camera frame, and a mask (N, P)."""
    return camera.unproject(crop_to_image_pixels(boxes, pixels, size))
