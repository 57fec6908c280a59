"""Everything one frame's crops need, for all boxes of all cameras in one vectorised pass.

The per-function API (``virtual_camera_rotations``, ``metadata_vectors``, ``crop_images``) is
the reference; this module fuses it for the runtime's hot path, where the cost of a NumPy call
on a 4-element array (microseconds) outweighs the arithmetic. Tests check it against the
reference functions value by value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from direg3d.geometry.boxes import CROP_SIZE, check_boxes
from direg3d.geometry.fisheye import FisheyeCamera
from direg3d.geometry.metadata import METADATA_DIM


@dataclass(frozen=True, eq=False)
class CropViews:
    """The crops' geometry for N boxes.

    Attributes
    ----------
    boxes : np.ndarray, (N, 4) float64
        Square boxes in the (mirrored, for left hands) image, pixels.
    rotations : np.ndarray, (N, 3, 3) float64
        R_vc, camera (mirrored for left hands) -> virtual camera.
    metadata : np.ndarray, (N, 28) float64
        Raw metadata in DESIGN.md's order.
    affines : np.ndarray, (N, 2, 3) float64
        Raw image pixels -> crop pixels (mirror included).
    """

    boxes: np.ndarray
    rotations: np.ndarray
    metadata: np.ndarray
    affines: np.ndarray


def camera_params(cameras: Sequence[FisheyeCamera]) -> np.ndarray:
    """(K, 9) fx, fy, cx, cy, k1..k4, valid angle per camera, for :func:`prepare_views`."""
    return np.array([[c.fx, c.fy, c.cx, c.cy, *c.k, c.valid_theta] for c in cameras])


def prepare_views(
    cameras: Sequence[FisheyeCamera],
    camera_index: np.ndarray,
    boxes: np.ndarray,
    mirror: np.ndarray,
    box_scale: float = 1.0,
    size: int = CROP_SIZE,
    params: np.ndarray | None = None,
) -> CropViews:
    """Square, mirror, and compute R_vc, metadata and crop affines for N detector boxes.

    Parameters
    ----------
    cameras : sequence of FisheyeCamera
    camera_index : np.ndarray, (N,) int
        Which camera each box is from.
    boxes : np.ndarray, (N, 4)
        Detector boxes x0, y0, x1, y1 in the raw (unmirrored) image, pixels; squared about
        their centres with side ``box_scale * max(w, h)``.
    mirror : np.ndarray, (N,) bool
        True for left hands: the box and everything after it live in the mirrored image.
    params : np.ndarray, (K, 9), optional
        ``camera_params(cameras)``, computed once by callers on a per-frame path.
    """
    boxes = check_boxes(boxes)
    idx = np.asarray(camera_index, dtype=np.intp)
    n = boxes.shape[0]
    params = (camera_params(cameras) if params is None else params)[idx]
    fx, fy, cx, cy = params[:, 0], params[:, 1], params[:, 2], params[:, 3]
    k = params[:, 4:8]
    sign = np.where(mirror, -1.0, 1.0)

    # square about the centre, then mirror the centre: u -> 2 cx - u
    centre_u = 0.5 * (boxes[:, 0] + boxes[:, 2])
    centre_v = 0.5 * (boxes[:, 1] + boxes[:, 3])
    side = box_scale * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    centre_u = cx + sign * (centre_u - cx)
    half = 0.5 * side
    sq = np.stack([centre_u - half, centre_v - half, centre_u + half, centre_v + half], axis=1)
    s = side / size

    # R_vc from the ray through the centre (see virtual_camera.rotations_to_optical_axis)
    a = (centre_u - cx) / fx
    b = (centre_v - cy) / fy
    theta_d = np.sqrt(a * a + b * b)
    theta = np.empty(n)
    for i, cam in enumerate(cameras):
        sel = idx == i
        if sel.any():
            theta[sel] = np.interp(theta_d[sel], *cam._table)
    k0, k1, k2, k3 = k[:, 0], k[:, 1], k[:, 2], k[:, 3]
    for _ in range(2):  # the table start is within 1e-8 rad: two Newton steps reach 1e-16
        t2 = theta * theta
        f = theta * (1.0 + t2 * (k0 + t2 * (k1 + t2 * (k2 + t2 * k3)))) - theta_d
        theta = theta - f / (
            1.0 + t2 * (3.0 * k0 + t2 * (5.0 * k1 + t2 * (7.0 * k2 + t2 * 9 * k3)))
        )
    if not bool(np.all(theta <= params[:, 8])):
        bad = int(np.nonzero(~(theta <= params[:, 8]))[0][0])
        raise ValueError(
            f"boxes[{bad}]: centre lies outside the lens' valid angle "
            f"({np.degrees(params[bad, 8]):.1f} deg)"
        )
    ratio = np.where(theta_d > 1e-300, np.sin(theta) / np.where(theta_d > 1e-300, theta_d, 1), 1.0)
    x, y, z = ratio * a, ratio * b, np.cos(theta)
    xi, yi = x / (1.0 + z), y / (1.0 + z)

    meta = np.zeros((n, METADATA_DIM))
    meta[:, 0] = np.hypot(centre_u - cx, centre_v - cy)
    meta[:, 1:5] = sq
    meta[:, 5] = s
    meta[:, 6] = 1.0 - x * xi
    meta[:, 7] = -x * yi
    meta[:, 8] = -x
    meta[:, 9] = meta[:, 7]
    meta[:, 10] = 1.0 - y * yi
    meta[:, 11] = -y
    meta[:, 12] = x
    meta[:, 13] = y
    meta[:, 14] = z
    meta[:, 15] = fx / s
    meta[:, 17] = (cx - sq[:, 0]) / s
    meta[:, 19] = fy / s
    meta[:, 20] = (cy - sq[:, 1]) / s
    meta[:, 23] = 1.0
    meta[:, 24:28] = k

    affines = np.zeros((n, 2, 3))
    affines[:, 0, 0] = sign / s
    affines[:, 0, 2] = (cx - sign * cx - sq[:, 0]) / s
    affines[:, 1, 1] = 1.0 / s
    affines[:, 1, 2] = -sq[:, 1] / s
    return CropViews(sq, meta[:, 6:15].reshape(n, 3, 3), meta, affines)


def warp_crops(
    images: Sequence[np.ndarray],
    image_index: np.ndarray,
    affines: np.ndarray,
    out: np.ndarray,
    size: int = CROP_SIZE,
) -> np.ndarray:
    """Write crops (N, size, size) into ``out`` with one ``cv2.warpAffine`` each (zero padding)."""
    for i in range(affines.shape[0]):
        cv2.warpAffine(
            images[image_index[i]],
            affines[i],
            (size, size),
            dst=out[i],
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
    return out[: affines.shape[0]]
