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
from direg3d.geometry.virtual_camera import _rotations_to_optical_axis


@dataclass(frozen=True, eq=False)
class CropViews:
    """The crops' geometry for N boxes.

    Attributes
    ----------
    boxes : np.ndarray, (N, 4) float64
        Square boxes in the image of the (mirrored, for left hands; rolled, for upright crops)
        camera, pixels: the crops' own camera.
    rotations : np.ndarray, (N, 3, 3) float64
        Camera (mirrored for left hands) -> virtual camera: R_vc, times the roll for upright
        crops (then ``metadata[:, 6:15]`` holds the rolled camera's R_vc).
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
    rig_rotations: np.ndarray | None = None,
) -> CropViews:
    """Square, mirror, and compute R_vc, metadata and crop affines for N detector boxes.

    With ``rig_rotations`` (R_rig_cam of each camera) every crop is upright in the headset: its
    virtual camera is the rig's forward-looking frame (x right, y down, z forward) turned by
    the smallest rotation onto the ray through the box centre, whatever the camera's roll on
    the headset (docs/ARCHITECTURE.md, "Upright virtual cameras"). That virtual camera is the
    smallest-rotation one of the camera rolled about its optical axis by some psi; the crop is
    cut from the image of that rolled camera (the raw image turned by psi about the principal
    point, which is exact: the lens is radial), and box, metadata and K' are that camera's, so
    none of them depends on how the camera is rolled. Without it, psi = 0 (the camera's own up).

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
    rig_rotations : np.ndarray, (K, 3, 3), optional
        R_rig_cam of each camera (camera -> rig frame, x right, y down, z forward).
    """
    boxes = check_boxes(boxes)
    idx = np.asarray(camera_index, dtype=np.intp)
    n = boxes.shape[0]
    mirror = np.asarray(mirror, dtype=bool).reshape(n)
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
    rot_total = None
    if rig_rotations is not None:
        # R_v_rig: the smallest rotation taking the ray (rig frame) onto the rig's forward axis;
        # camera -> virtual = R_v_rig R_rig_cam (mirrored world for left hands: M R M)
        r = np.asarray(rig_rotations, dtype=np.float64)[idx]
        r = np.where(mirror[:, None, None], r * _MIRROR_CONJUGATE, r)
        ray_rig = np.einsum("nij,nj->ni", r, np.stack([x, y, z], axis=1))
        rot_total = _rotations_to_optical_axis(ray_rig) @ r
        # its roll psi about the ray against the camera's smallest rotation: R_total =
        # Rz(psi) R_min(ray), and Rz(psi) R_min(ray) = R_min(Rz(psi) ray) Rz(psi)
        r_min = _rotations_to_optical_axis(np.stack([x, y, z], axis=1))
        q = np.einsum("nij,nkj->nik", rot_total, r_min)
        cos_psi, sin_psi = q[:, 0, 0], q[:, 1, 0]
        norm = np.hypot(cos_psi, sin_psi)
        cos_psi, sin_psi = cos_psi / norm, sin_psi / norm
        # the rolled camera's normalised coordinates and ray; its box centre in its image
        a, b = cos_psi * a - sin_psi * b, sin_psi * a + cos_psi * b
        x, y = cos_psi * x - sin_psi * y, sin_psi * x + cos_psi * y
        centre_u, centre_v = cx + fx * a, cy + fy * b
        sq = np.stack([centre_u - half, centre_v - half, centre_u + half, centre_v + half], axis=1)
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

    # raw pixel -> mirrored pixel (u -> 2 cx - u) -> rolled camera's pixel -> crop pixel
    affines = np.zeros((n, 2, 3))
    if rot_total is None:
        affines[:, 0, 0] = sign / s
        affines[:, 0, 2] = (cx - sign * cx - sq[:, 0]) / s
        affines[:, 1, 1] = 1.0 / s
        affines[:, 1, 2] = -sq[:, 1] / s
        rotations = meta[:, 6:15].reshape(n, 3, 3)
    else:
        # the rolled camera's pixel: p' = pp + A (p_m - pp), A = K R2(psi) K^-1
        a00, a01 = cos_psi, -sin_psi * fx / fy
        a10, a11 = sin_psi * fy / fx, cos_psi
        du, dv = -cx, -cy  # p_m - pp = (sign (u - cx), v - cy)
        affines[:, 0, 0] = a00 * sign / s
        affines[:, 0, 1] = a01 / s
        affines[:, 0, 2] = (cx + a00 * sign * du + a01 * dv - sq[:, 0]) / s
        affines[:, 1, 0] = a10 * sign / s
        affines[:, 1, 1] = a11 / s
        affines[:, 1, 2] = (cy + a10 * sign * du + a11 * dv - sq[:, 1]) / s
        rotations = rot_total
    return CropViews(sq, rotations, meta, affines)


#: M R M with M = diag(-1, 1, 1), elementwise: a rotation's twin in the mirrored world.
_MIRROR_CONJUGATE = np.array([[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]])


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
