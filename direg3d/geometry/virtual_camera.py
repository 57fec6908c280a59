"""Virtual cameras: a camera at the same centre whose optical axis is the ray through a box centre.

DESIGN.md: ``R_vc`` maps camera-frame coordinates into the virtual camera (p_v = R_vc p_c), so
``R_vc @ ray = (0, 0, 1)``, and it is the smallest such rotation (about the axis ray x z). A hand
anywhere in the fisheye image then looks centred, which is what the paper's 9-D "rotation
between the optical axis and hand box centre" metadata describes (section 4.1).
"""

from __future__ import annotations

import numpy as np

from direg3d.geometry._checks import check_last_dim
from direg3d.geometry.boxes import box_centres, check_boxes
from direg3d.geometry.fisheye import FisheyeCamera


def rotations_to_optical_axis(rays: np.ndarray) -> np.ndarray:
    """Smallest rotations taking unit rays (N, 3) onto (0, 0, 1); shape (N, 3, 3).

    With v = ray x z and c = ray . z, R = I + [v]x + [v]x^2 / (1 + c) (Rodrigues' formula for
    the rotation about v by acos(c)). Rays must make less than 180 degrees with the axis.
    """
    return _rotations_to_optical_axis(check_last_dim(rays, 3, "rays"))


def _rotations_to_optical_axis(rays: np.ndarray) -> np.ndarray:
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    # R = I + [v]x + [v]x^2 / (1 + c), v = ray x z = (y, -x, 0), c = z, written out entry by entry
    xi, yi = x / (1.0 + z), y / (1.0 + z)
    out = np.empty((*x.shape, 3, 3))
    out[..., 0, 0] = 1.0 - x * xi
    out[..., 0, 1] = -x * yi
    out[..., 0, 2] = -x
    out[..., 1, 0] = out[..., 0, 1]
    out[..., 1, 1] = 1.0 - y * yi
    out[..., 1, 2] = -y
    out[..., 2, 0] = x
    out[..., 2, 1] = y
    out[..., 2, 2] = z
    return out


def virtual_camera_rotations(camera: FisheyeCamera, boxes: np.ndarray) -> np.ndarray:
    """R_vc (N, 3, 3) for boxes (N, 4) in ``camera``'s image.

    Raises ``ValueError`` when a box centre lies outside the lens' valid angle.
    """
    return _virtual_camera_rotations(camera, check_boxes(boxes))


def _virtual_camera_rotations(camera: FisheyeCamera, boxes: np.ndarray) -> np.ndarray:
    rays, valid = camera.unproject(box_centres(boxes))
    if not valid.all():
        bad = int(np.nonzero(~valid)[0][0])
        raise ValueError(
            f"boxes[{bad}]: centre {box_centres(boxes)[bad].tolist()} lies outside the lens' "
            f"valid angle ({np.degrees(camera.valid_theta):.1f} deg)"
        )
    return _rotations_to_optical_axis(rays)


def camera_to_virtual(rotations: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, P, 3) in the camera frame -> virtual camera frames, using R_vc (N, 3, 3)."""
    return np.einsum("nij,npj->npi", rotations, np.asarray(points, dtype=np.float64))


def virtual_to_camera(rotations: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, P, 3) in virtual camera frames -> the camera frame (R_vc^T p_v)."""
    return np.einsum("nji,npj->npi", rotations, np.asarray(points, dtype=np.float64))
