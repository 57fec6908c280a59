"""Other lens models as the runtime's lens: a Kannala-Brandt fit, once, at import.

The tracker, the renderer and the network's metadata share one lens model, OpenCV's fisheye
(Kannala-Brandt, :class:`~direg3d.geometry.fisheye.FisheyeCamera`). Headset calibrations also
come in others: the double sphere model (Kalibr's ``ds``, as Basalt and Monado calibrate
headset cameras) and the pinhole model with radial-tangential or rational distortion (Kalibr's
``radtan``, OpenCV's 4-14 coefficients). Such a lens is fitted once: pixels on a grid over the
image are unprojected through the source model, and f theta_d(theta) = f (theta + k1 theta^3 +
k2 theta^5 + k3 theta^7 + k4 theta^9) about a principal point, linear in f, f k1..f k4 (f a
scale of the source's fx and fy: a double sphere's focal length is not the angle's slope at the
centre) and the principal point's shift, is solved by least squares in pixels. The fit reports
its reprojection error over the grid; a lens that it cannot follow (tangential distortion, a
lens that is not rotationally symmetric) shows there, and importers refuse it above a
tolerance.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from direg3d.geometry._checks import check_last_dim
from direg3d.geometry.fisheye import FisheyeCamera

#: the importers' default tolerance: the largest reprojection error (px) of an accepted fit
MAX_FIT_ERROR_PX = 1.0


def double_sphere_project(
    points: np.ndarray, fx: float, fy: float, cx: float, cy: float, xi: float, alpha: float
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) -> pixels (N, 2) and valid (N,) through the double sphere
    model (Usenko, Demmel and Cremers 2018, Kalibr's ``ds``)."""
    p = check_last_dim(points, 3, "points")
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    d1 = np.sqrt(x * x + y * y + z * z)
    zs = xi * d1 + z
    d2 = np.sqrt(x * x + y * y + zs * zs)
    den = alpha * d2 + (1.0 - alpha) * zs
    w1 = alpha / (1.0 - alpha) if alpha <= 0.5 else (1.0 - alpha) / alpha
    w2 = (w1 + xi) / np.sqrt(2.0 * w1 * xi + xi * xi + 1.0)
    valid = (z > -w2 * d1) & (den > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        px = np.stack([fx * x / den + cx, fy * y / den + cy], axis=-1)
    return px, valid & np.isfinite(px).all(-1)


def double_sphere_unproject(
    pixels: np.ndarray, fx: float, fy: float, cx: float, cy: float, xi: float, alpha: float
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) -> unit rays (N, 3) in the camera frame and valid (N,): the double sphere
    model's closed-form inverse."""
    px = check_last_dim(pixels, 2, "pixels")
    mx = (px[:, 0] - cx) / fx
    my = (px[:, 1] - cy) / fy
    r2 = mx * mx + my * my
    valid = np.ones(len(px), bool) if alpha <= 0.5 else r2 <= 1.0 / (2.0 * alpha - 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mz = (1.0 - alpha * alpha * r2) / (
            alpha * np.sqrt(np.maximum(1.0 - (2.0 * alpha - 1.0) * r2, 0.0)) + 1.0 - alpha
        )
        s = (mz * xi + np.sqrt(mz * mz + (1.0 - xi * xi) * r2)) / (mz * mz + r2)
        rays = np.stack([s * mx, s * my, s * mz - xi], axis=-1)
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    valid &= np.isfinite(rays).all(-1)
    return rays, valid


def pinhole_unproject(
    pixels: np.ndarray,
    camera_matrix: np.ndarray,
    distortion: np.ndarray,
    tolerance_px: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) -> unit rays (N, 3) and valid (N,) through OpenCV's pinhole model with
    ``distortion`` (4, 5, 8, 12 or 14 coefficients: k1 k2 p1 p2 [k3 [k4 k5 k6 ...]]): OpenCV's
    iterative ``undistortPoints``, kept where the ray projects back within ``tolerance_px``
    (past its valid field the iteration does not converge)."""
    px = check_last_dim(pixels, 2, "pixels")
    k = np.asarray(camera_matrix, np.float64).reshape(3, 3)
    d = np.asarray(distortion, np.float64).reshape(-1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    norm = cv2.undistortPoints(px.reshape(-1, 1, 2), k, d, None, None, None, crit).reshape(-1, 2)
    rays = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
    back, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), k, d)
    valid = np.isfinite(rays).all(-1) & (
        np.linalg.norm(back.reshape(-1, 2) - px, axis=-1) <= tolerance_px
    )
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True), valid


@dataclass(frozen=True)
class LensFit:
    """A Kannala-Brandt camera fitted to another lens (:func:`fit_kannala_brandt`).

    camera: the fitted ``FisheyeCamera`` (the source's size; its fx and fy scaled by one fitted
    factor, its principal point shifted, k1..k4 fitted; ``max_theta`` the widest angle the source
    has a ray for on the image). rms_px, max_px: its reprojection error (px) over the grid's
    pixels it covers. samples: the grid's pixels with a ray in the source model; uncovered: how
    many of them the fitted camera has no pixel for.
    """

    camera: FisheyeCamera
    rms_px: float
    max_px: float
    samples: int
    uncovered: int

    def refusal(self, max_error_px: float) -> str | None:
        """Why an importer refuses this fit at a tolerance of ``max_error_px`` (None: it
        does not): off by more than that anywhere, or pixels left without a ray."""
        if self.max_px <= max_error_px and not self.uncovered:
            return None
        return (
            f"its Kannala-Brandt fit is {self.max_px:.2f} px off at worst (rms {self.rms_px:.2f}, "
            f"{self.uncovered} of {self.samples} grid pixels without a ray), over "
            f"max_fit_error_px {max_error_px:g}"
        )


def fit_kannala_brandt(
    unproject: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    width: int,
    height: int,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    step_px: float = 8.0,
) -> LensFit:
    """Fit a Kannala-Brandt camera (``width`` x ``height``; focal lengths a common multiple of
    fx, fy; the principal point cx, cy shifted) to the lens whose ``unproject`` maps pixels
    (N, 2) to camera-frame rays (N, 3) and valid (N,), over a grid of pixels ``step_px`` apart
    (the module docstring)."""
    if not (width > 0 and height > 0 and step_px > 0):
        raise ValueError(f"width, height, step_px: expected > 0, got {width}, {height}, {step_px}")
    # edge to edge (pixel centres are whole numbers: the image spans -0.5 .. size - 0.5), so
    # that the fitted lens' valid angle reaches the image's corners
    us = np.linspace(-0.5, width - 0.5, int(np.ceil(width / step_px)) + 1)
    vs = np.linspace(-0.5, height - 0.5, int(np.ceil(height / step_px)) + 1)
    px = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    rays, valid = unproject(px)
    rays, px = np.asarray(rays, np.float64)[valid], px[valid]
    if len(px) < 8:
        raise ValueError(f"unproject: expected rays for the image's pixels, got {len(px)}")
    rho = np.hypot(rays[:, 0], rays[:, 1])
    theta = np.arctan2(rho, rays[:, 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(rho > 1e-12, rays[:, 0] / rho, 0.0)
        sin = np.where(rho > 1e-12, rays[:, 1] / rho, 0.0)
    powers = np.stack([theta, theta**3, theta**5, theta**7, theta**9], axis=1)
    n = len(px)
    one, zero = np.ones((n, 1)), np.zeros((n, 1))
    a = np.concatenate(
        [
            np.concatenate([fx * cos[:, None] * powers, one, zero], axis=1),
            np.concatenate([fy * sin[:, None] * powers, zero, one], axis=1),
        ]
    )
    b = np.concatenate([px[:, 0] - cx, px[:, 1] - cy])
    c, *_ = np.linalg.lstsq(a, b, rcond=None)  # f, f k1, ..., f k4, dcx, dcy
    camera = FisheyeCamera(
        float(fx * c[0]), float(fy * c[0]), float(cx + c[5]), float(cy + c[6]),
        tuple(map(float, c[1:5] / c[0])), int(width), int(height), float(theta.max()) + 1e-6,
    )  # fmt: skip
    fitted, ok = camera.project(rays)
    err = np.linalg.norm(fitted - px, axis=-1)[ok]
    return LensFit(
        camera,
        float(np.sqrt(np.mean(err**2))) if len(err) else float("inf"),
        float(err.max()) if len(err) else float("inf"),
        int(len(px)),
        int((~ok).sum()),
    )


def fit_double_sphere(
    fx: float, fy: float, cx: float, cy: float, xi: float, alpha: float, width: int, height: int
) -> LensFit:
    """:func:`fit_kannala_brandt` of a double sphere camera."""
    return fit_kannala_brandt(
        lambda px: double_sphere_unproject(px, fx, fy, cx, cy, xi, alpha),
        width, height, fx, fy, cx, cy,
    )  # fmt: skip


def fit_pinhole(
    camera_matrix: np.ndarray, distortion: np.ndarray, width: int, height: int
) -> LensFit:
    """:func:`fit_kannala_brandt` of an OpenCV pinhole camera (``pinhole_unproject``)."""
    k = np.asarray(camera_matrix, np.float64).reshape(3, 3)
    d = np.asarray(distortion, np.float64).reshape(-1)
    return fit_kannala_brandt(
        lambda px: pinhole_unproject(px, k, d), width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    )
