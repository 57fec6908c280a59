"""Rigid transforms and rotations, batched over leading axes."""

from __future__ import annotations

import numpy as np

from direg3d.geometry._checks import check_last_dim, check_shape


def rotation_x(angle: float) -> np.ndarray:
    """Right-handed rotation about x by ``angle`` radians, shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(angle: float) -> np.ndarray:
    """Right-handed rotation about y by ``angle`` radians, shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_z(angle: float) -> np.ndarray:
    """Right-handed rotation about z by ``angle`` radians, shape (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle vectors (..., 3) radians -> rotation matrices (..., 3, 3)."""
    rotvec = check_last_dim(rotvec, 3, "rotvec")
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    axis = rotvec / np.maximum(angle, 1e-12)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    kmat = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*x.shape, 3, 3)
    s = np.sin(angle)[..., None]
    c = np.cos(angle)[..., None]
    return np.eye(3) + s * kmat + (1.0 - c) * (kmat @ kmat)


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from R (3, 3) and t (3,) (metres)."""
    out = np.eye(4)
    out[:3, :3] = check_shape(rotation, (3, 3), "rotation")
    out[:3, 3] = check_shape(translation, (3,), "translation")
    return out


def invert_transform(transform: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (R^T, -R^T t), batched over leading axes."""
    transform = np.asarray(transform, dtype=np.float64)
    rot = transform[..., :3, :3]
    t = transform[..., :3, 3]
    out = np.zeros_like(transform)
    out[..., :3, :3] = np.swapaxes(rot, -1, -2)
    out[..., :3, 3] = -np.einsum("...ji,...j->...i", rot, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3): R p + t."""
    transform = check_shape(transform, (4, 4), "transform")
    points = check_last_dim(points, 3, "points")
    return points @ transform[:3, :3].T + transform[:3, 3]


def kabsch_rotations(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Rotations r (N, 3, 3) with r @ p_k ~ g_k in least squares, for centred point sets
    (N, K, 3) (Kabsch; a reflection is never returned)."""
    h = np.einsum("nki,nkj->nij", p, g)
    u, s, vt = np.linalg.svd(h)
    d = np.sign(
        np.linalg.det(np.einsum("nij,njk->nik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1)))
    )
    corr = np.ones_like(s)
    corr[:, -1] = d
    return np.einsum("nji,nj,nkj->nik", vt, corr, u)  # V diag U^T
