"""Input checks shared by the public entry points: they raise ``ValueError`` naming the argument."""

from __future__ import annotations

import numpy as np


def check_last_dim(array: np.ndarray, size: int, name: str) -> np.ndarray:
    """Return ``array`` as float64 after checking that its last axis has ``size`` entries."""
    array = np.asarray(array, dtype=np.float64)
    if array.ndim == 0 or array.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {array.shape}")
    return array


def check_shape(array: np.ndarray, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """Return ``array`` as float64 after checking its shape; ``None`` matches any length."""
    array = np.asarray(array, dtype=np.float64)
    ok = array.ndim == len(shape) and all(
        want is None or want == got for want, got in zip(shape, array.shape, strict=False)
    )
    if not ok:
        pretty = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {pretty}, got {array.shape}")
    return array


def check_rotation(matrix: np.ndarray, name: str, atol: float = 1e-2) -> np.ndarray:
    """Re-orthonormalise a nearly orthonormal 3x3 matrix, refusing one that is not a rotation.

    Hand-edited calibration files round rotations to a few decimals; within ``atol`` (max abs
    entry of R^T R - I) the nearest rotation (SVD) is returned.
    """
    matrix = check_shape(matrix, (3, 3), name)
    if not np.isfinite(matrix).all():
        raise ValueError(f"{name}: expected a finite rotation matrix, got {matrix.tolist()}")
    err = np.abs(matrix.T @ matrix - np.eye(3)).max()
    det = np.linalg.det(matrix)
    if err > atol or det <= 0:
        raise ValueError(
            f"{name}: expected a rotation matrix (orthonormal within {atol}, det +1), got "
            f"max |R^T R - I| = {err:.3g} and det = {det:.4g}: {np.round(matrix, 4).tolist()}"
        )
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
