"""Extrinsics between the two virtual cameras of one hand seen by cameras a and b.

Paper section 4.2: instead of the cameras' own extrinsics the network gets the rotation and
translation between the two virtual cameras that look at the hand's boxes. With
p_rig = R_a p_a + t_a (``T_rig_cam``) and p_va = R_vc_a p_a:

    p_vb = R_ab p_va + t_ab,   R_ab = R_vc_b R_b^T R_a R_vc_a^T,   t_ab = R_vc_b R_b^T (t_a - t_b)
"""

from __future__ import annotations

import numpy as np

from direg3d.geometry._checks import check_shape


def stereo_extrinsics(
    rotations_a: np.ndarray,
    T_rig_cam_a: np.ndarray,  # noqa: N803 - the frame-naming convention of DESIGN.md
    rotations_b: np.ndarray,
    T_rig_cam_b: np.ndarray,  # noqa: N803
) -> tuple[np.ndarray, np.ndarray]:
    """R_ab (N, 3, 3) and t_ab (N, 3) metres for N pairs.

    Parameters
    ----------
    rotations_a, rotations_b : np.ndarray, shape (N, 3, 3)
        R_vc of each pair's crop in camera a and in camera b.
    T_rig_cam_a, T_rig_cam_b : np.ndarray, shape (4, 4) or (N, 4, 4)
        Camera-to-rig transforms of the two cameras.
    """
    ra = check_shape(rotations_a, (None, 3, 3), "rotations_a")
    rb = check_shape(rotations_b, (None, 3, 3), "rotations_b")
    ta = np.broadcast_to(np.asarray(T_rig_cam_a, dtype=np.float64), (ra.shape[0], 4, 4))
    tb = np.broadcast_to(np.asarray(T_rig_cam_b, dtype=np.float64), (rb.shape[0], 4, 4))
    # camera a -> camera b, then virtual a -> virtual b
    r_b_t = np.swapaxes(tb[:, :3, :3], 1, 2)
    r_cam = r_b_t @ ta[:, :3, :3]
    t_cam = np.einsum("nij,nj->ni", r_b_t, ta[:, :3, 3] - tb[:, :3, 3])
    r_ab = rb @ r_cam @ np.swapaxes(ra, 1, 2)
    t_ab = np.einsum("nij,nj->ni", rb, t_cam)
    return r_ab, t_ab


def stereo_vectors(r_ab: np.ndarray, t_ab: np.ndarray) -> np.ndarray:
    """The 12 values per pair that DESIGN.md defines: R_ab row-major, then t_ab; shape (N, 12)."""
    r_ab = check_shape(r_ab, (None, 3, 3), "r_ab")
    t_ab = check_shape(t_ab, (r_ab.shape[0], 3), "t_ab")
    return np.concatenate([r_ab.reshape(-1, 9), t_ab], axis=1)


def triangulate_midpoints(
    centres_a: np.ndarray, points_a: np.ndarray, centres_b: np.ndarray, points_b: np.ndarray
) -> np.ndarray:
    """Midpoints of closest approach between the rays centre_a -> point_a and centre_b -> point_b.

    Parameters
    ----------
    centres_a, centres_b : np.ndarray, shape (N, 3)
        Camera centres, metres, one frame (e.g. the rig's).
    points_a, points_b : np.ndarray, shape (N, K, 3)
        A point on each ray (e.g. a prediction in that camera), same frame.

    Returns
    -------
    np.ndarray, shape (N, K, 3)
        The midpoint between the two rays' closest points; the intersection when they meet.
        Parallel rays (no depth from the pair) give the midpoint of the two centres' feet.
    """
    centres_a = check_shape(centres_a, (None, 3), "centres_a")
    n = centres_a.shape[0]
    centres_b = check_shape(centres_b, (n, 3), "centres_b")
    points_a = check_shape(points_a, (n, None, 3), "points_a")
    points_b = check_shape(points_b, points_a.shape, "points_b")
    da = points_a - centres_a[:, None]
    db = points_b - centres_b[:, None]
    da /= np.linalg.norm(da, axis=-1, keepdims=True)
    db /= np.linalg.norm(db, axis=-1, keepdims=True)
    w0 = (centres_a - centres_b)[:, None]
    b = (da * db).sum(-1)
    d, e = (da * w0).sum(-1), (db * w0).sum(-1)
    den = np.maximum(1.0 - b * b, 1e-12)  # unit directions
    s, t = (b * e - d) / den, (e - b * d) / den
    return 0.5 * (centres_a[:, None] + s[..., None] * da + centres_b[:, None] + t[..., None] * db)
