"""Left hands are mirrored into right hands (DESIGN.md "Hand side").

The mirror is about the vertical line through the principal point: u -> 2 cx - u in the image,
x -> -x in the camera frame. For a radial lens without skew, projection commutes with it:
project(mirror(X)) == mirror(project(X)).
"""

from __future__ import annotations

import cv2
import numpy as np

from direg3d.geometry.boxes import check_boxes

#: Diagonal of the camera-frame mirror (x -> -x): a reflection, det = -1.
MIRROR_CAMERA = np.diag([-1.0, 1.0, 1.0])


def mirror_points(points: np.ndarray) -> np.ndarray:
    """Camera-frame points (..., 3): x -> -x."""
    out = np.array(points, dtype=np.float64, copy=True)
    out[..., 0] *= -1.0
    return out


def mirror_pixels(pixels: np.ndarray, cx: float) -> np.ndarray:
    """Pixels (..., 2): u -> 2 cx - u."""
    out = np.array(pixels, dtype=np.float64, copy=True)
    out[..., 0] = 2.0 * cx - out[..., 0]
    return out


def mirror_boxes(boxes: np.ndarray, cx: float) -> np.ndarray:
    """Boxes (N, 4): x0' = 2 cx - x1, x1' = 2 cx - x0 (y unchanged)."""
    boxes = check_boxes(boxes)
    return np.stack(
        [2.0 * cx - boxes[:, 2], boxes[:, 1], 2.0 * cx - boxes[:, 0], boxes[:, 3]], axis=1
    )


def mirror_rotations(rotations: np.ndarray) -> np.ndarray:
    """Conjugate rotations (..., 3, 3) by the mirror: M R M (still a proper rotation)."""
    return MIRROR_CAMERA @ np.asarray(rotations, dtype=np.float64) @ MIRROR_CAMERA


def mirror_transform(t_rig_cam: np.ndarray) -> np.ndarray:
    """T_rig_cam (..., 4, 4) in the mirrored world where a left hand becomes a right hand.

    Camera frames are mirrored (p' = M p) and so is the rig frame (p'_rig = M p_rig), so
    p'_rig = (M R M) p' + M t.
    """
    out = np.array(t_rig_cam, dtype=np.float64, copy=True)
    out[..., :3, :3] = MIRROR_CAMERA @ out[..., :3, :3] @ MIRROR_CAMERA
    out[..., :3, 3] = out[..., :3, 3] @ MIRROR_CAMERA
    return out


def mirror_image(image: np.ndarray, cx: float) -> np.ndarray:
    """The whole image mirrored about u = cx (pixels mapped from outside are 0)."""
    h, w = image.shape[:2]
    affine = np.array([[-1.0, 0.0, 2.0 * cx], [0.0, 1.0, 0.0]])
    return cv2.warpAffine(
        image, affine, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
