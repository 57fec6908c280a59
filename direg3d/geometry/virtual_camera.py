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
    rays = check_last_dim(rays, 3, "rays")
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    x, y, z = rays[..., 0], rays[..., 1], rays[..., 2]
    # v = ray x (0, 0, 1) = (y, -x, 0)
    vx, vy = y, -x
    zero = np.zeros_like(x)
    vhat = np.stack([zero, zero, vy, zero, zero, -vx, -vy, vx, zero], axis=-1)
    vhat = vhat.reshape(*x.shape, 3, 3)
    inv = 1.0 / (1.0 + z)
    return np.eye(3) + vhat + (vhat @ vhat) * inv[..., None, None]


def virtual_camera_rotations(camera: FisheyeCamera, boxes: np.ndarray) -> np.ndarray:
    """R_vc (N, 3, 3) for boxes (N, 4) in ``camera``'s image.

    Raises ``ValueError`` when a box centre lies outside the lens' valid angle.
    """
    boxes = check_boxes(boxes)
    rays, valid = camera.unproject(box_centres(boxes))
    if not valid.all():
        bad = int(np.nonzero(~valid)[0][0])
        raise ValueError(
            f"boxes[{bad}]: centre {box_centres(boxes)[bad].tolist()} lies outside the lens' "
            f"valid angle ({np.degrees(camera.valid_theta):.1f} deg)"
        )
    return rotations_to_optical_axis(rays)


def camera_to_virtual(rotations: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, P, 3) in the camera frame -> virtual camera frames, using R_vc (N, 3, 3)."""
    return np.einsum("nij,npj->npi", rotations, np.asarray(points, dtype=np.float64))


def virtual_to_camera(rotations: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, P, 3) in virtual camera frames -> the camera frame (R_vc^T p_v)."""
    return np.einsum("nji,npj->npi", rotations, np.asarray(points, dtype=np.float64))
