"""Kannala-Brandt equidistant fisheye camera, exactly OpenCV's ``cv2.fisheye`` model.

The model (OpenCV, ``modules/calib3d/src/fisheye.cpp``; Kannala and Brandt, TPAMI 2006):

    theta   = atan2(sqrt(x^2 + y^2), z)            angle of the ray from the optical axis
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    u       = fx * theta_d * x / sqrt(x^2 + y^2) + cx
    v       = fy * theta_d * y / sqrt(x^2 + y^2) + cy

There is no skew. OpenCV computes theta from ``atan(r)`` with ``r = |(x, y)| / z``, which equals
``atan2`` for points in front of the camera; ``atan2`` keeps the maths valid up to 180 degrees,
so a lens whose valid angle exceeds 90 degrees needs no second code path. A pinhole-like lens is
just a parameter set, never a different function.

Functions come first (they work on arrays of any leading shape); :class:`FisheyeCamera` is a thin
frozen dataclass over them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from direg3d.geometry._checks import check_last_dim

#: Smallest slope d theta_d / d theta accepted inside the valid angle. Where the slope nears 0 the
#: lens compresses many angles into one pixel and no inverse is well conditioned; 0.1 (ten
#: times the compression at the centre) keeps the round trip at 1e-12 rad.
MIN_SLOPE = 0.1

#: Newton iterations for inverting theta_d(theta); quadratic convergence reaches 1e-15 rad in
#: far fewer, the rest are cheap insurance near the edge of the field of view.
_NEWTON_ITERS = 12


def distort_theta(theta: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Kannala-Brandt polynomial theta_d(theta).

    Parameters
    ----------
    theta : np.ndarray, any shape, radians
        Angle between the ray and the optical axis.
    k : np.ndarray, shape (4,)
        Distortion coefficients k1..k4.

    Returns
    -------
    np.ndarray, same shape as ``theta``
        Distorted angle theta_d (dimensionless: the radius in the z=1 image plane after
        distortion).
    """
    t2 = theta * theta
    return theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))


def _distort_theta_derivative(
    theta: np.ndarray, k: np.ndarray, t2: np.ndarray | None = None
) -> np.ndarray:
    """d theta_d / d theta = 1 + t2 (3 k1 + t2 (5 k2 + t2 (7 k3 + 9 t2 k4))), t2 = theta^2
    (``t2`` where already computed), by Horner's rule in place: one array, no temporary per
    step."""
    t2 = theta * theta if t2 is None else t2
    deriv = t2 * 9.0
    deriv *= k[3]
    deriv += 7.0 * k[2]
    deriv *= t2
    deriv += 5.0 * k[1]
    deriv *= t2
    deriv += 3.0 * k[0]
    deriv *= t2
    deriv += 1.0
    return deriv


def monotonic_theta_limit(k: np.ndarray | tuple[float, ...]) -> float:
    """Largest angle up to which theta_d(theta) increases with slope >= ``MIN_SLOPE``.

    Beyond the first stationary point two rays share one pixel and the lens model is no longer
    invertible; just before it the inverse is ill conditioned. No valid field of view may extend
    past this limit (capped at pi).

    Parameters
    ----------
    k : array-like, shape (4,)
        Distortion coefficients k1..k4.

    Returns
    -------
    float
        The limit in radians.
    """
    k = np.asarray(k, dtype=np.float64)
    # on a fixed grid, in place (a synthetic frame builds two cameras): 0.37 -> 0.05 ms
    below = _distort_theta_derivative(_LIMIT_THETA, k, _LIMIT_THETA_SQ) < MIN_SLOPE
    first = int(np.argmax(below))
    if not below[first]:
        return math.pi
    return float(_LIMIT_THETA[max(first - 1, 0)])


#: the angles (rad) :func:`monotonic_theta_limit` samples, and their squares (read-only)
_LIMIT_THETA = np.linspace(0.0, math.pi, 20001)
_LIMIT_THETA_SQ = _LIMIT_THETA * _LIMIT_THETA
_LIMIT_THETA.flags.writeable = False
_LIMIT_THETA_SQ.flags.writeable = False


def project_points_kannala_brandt(
    points: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    k: np.ndarray,
    max_theta: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to fisheye pixels.

    Parameters
    ----------
    points : np.ndarray, shape (..., 3), metres, camera frame (OpenCV: x right, y down, z fwd)
    fx, fy, cx, cy : float
        Intrinsics in pixels.
    k : np.ndarray, shape (4,)
        Distortion coefficients k1..k4.
    max_theta : float
        Largest valid angle from the optical axis, radians.

    Returns
    -------
    pixels : np.ndarray, shape (..., 2), float64, pixels
        Projections; also computed (but meaningless) where ``valid`` is False.
    valid : np.ndarray, shape (...), bool
        False for points at the camera centre or beyond ``max_theta`` (which includes every
        point behind the camera when ``max_theta <= pi / 2``).
    """
    points = np.asarray(points, dtype=np.float64)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    rho = np.hypot(x, y)
    theta = np.arctan2(rho, z)
    theta_d = distort_theta(theta, k)
    # On the optical axis theta_d / rho -> (1 + ...) / z; use that limit to avoid 0 / 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(rho > 1e-300, theta_d / np.where(rho > 1e-300, rho, 1.0), 1.0 / z)
        pixels = np.stack([fx * scale * x + cx, fy * scale * y + cy], axis=-1)
    valid = (theta < max_theta) & np.isfinite(pixels).all(axis=-1) & ((rho > 0) | (z > 0))
    return pixels, valid


def unproject_pixels_kannala_brandt(
    pixels: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    k: np.ndarray,
    max_theta: float,
    table: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays through fisheye pixels (the inverse of :func:`project_points_kannala_brandt`).

    theta is solved from theta_d by Newton's method, clamped to [0, max_theta]; on the valid
    range theta_d is strictly increasing with slope >= ``MIN_SLOPE`` (see
    :func:`monotonic_theta_limit`), so the root is unique. Newton starts at theta = theta_d, or,
    with ``table`` (see :func:`inverse_table`), at a linear interpolation that is already within
    1e-6 rad, so that two or three steps reach 1e-15 rad.

    Parameters
    ----------
    pixels : np.ndarray, shape (..., 2), pixels
    fx, fy, cx, cy : float
    k : np.ndarray, shape (4,)
    max_theta : float
        Largest valid angle, radians; pixels whose theta_d exceeds theta_d(max_theta) are invalid.

    Returns
    -------
    rays : np.ndarray, shape (..., 3), float64
        Unit vectors in the camera frame.
    valid : np.ndarray, shape (...), bool
        False for pixels outside the lens' valid angle or non-finite input.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    a = (pixels[..., 0] - cx) / fx
    b = (pixels[..., 1] - cy) / fy
    theta_d = np.sqrt(a * a + b * b)
    theta = _solve_theta(theta_d, k, max_theta, table)
    valid = theta >= 0.0
    theta = np.maximum(theta, 0.0)
    sin_t = np.sin(theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(theta_d > 1e-300, sin_t / theta_d, 1.0)
    rays = np.stack([ratio * a, ratio * b, np.cos(theta)], axis=-1)
    if not valid.all():
        rays[~valid] = np.nan
    return rays, valid


def inverse_table(
    k: np.ndarray, max_theta: float, size: int = 4097
) -> tuple[np.ndarray, np.ndarray]:
    """(theta_d, theta) samples, shape (size,) each, for starting Newton by interpolation."""
    theta = np.linspace(0.0, max_theta, size)
    return distort_theta(theta, np.asarray(k, dtype=np.float64)), theta


def _solve_theta(
    theta_d: np.ndarray,
    k: np.ndarray,
    max_theta: float,
    table: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """theta with theta_d(theta) = theta_d by Newton's method; -1 where no valid theta exists.

    Runs on the runtime's hot path, so it stops as soon as every step is below 1e-15 rad.
    """
    k0, k1, k2, k3 = (float(v) for v in k)
    t2 = max_theta * max_theta
    theta_d_max = max_theta * (1.0 + t2 * (k0 + t2 * (k1 + t2 * (k2 + t2 * k3))))
    valid = theta_d <= theta_d_max  # False for NaN too
    target = np.where(valid, theta_d, 0.0)
    theta = np.minimum(target, max_theta) if table is None else np.interp(target, *table)
    d0, d1, d2, d3 = 3.0 * k0, 5.0 * k1, 7.0 * k2, 9.0 * k3
    for _ in range(_NEWTON_ITERS):
        t2 = theta * theta
        f = theta * (1.0 + t2 * (k0 + t2 * (k1 + t2 * (k2 + t2 * k3)))) - target
        step = f / (1.0 + t2 * (d0 + t2 * (d1 + t2 * (d2 + t2 * d3))))
        theta = np.minimum(np.maximum(theta - step, 0.0), max_theta)
        if np.abs(step).max(initial=0.0) < 1e-15:
            break
    return np.where(valid, theta, -1.0)


@dataclass(frozen=True)
class FisheyeCamera:
    """A Kannala-Brandt (OpenCV ``cv2.fisheye``) camera.

    Parameters
    ----------
    fx, fy, cx, cy : float
        Intrinsics in pixels; the principal point in OpenCV's convention (pixel centres at
        integer coordinates).
    k : tuple of 4 floats
        Distortion coefficients k1..k4 (all zero: equidistant lens, theta_d = theta).
    width, height : int
        Image size in pixels.
    max_theta : float, optional
        Largest valid angle from the optical axis, radians. Defaults to 90 degrees; it is
        always clamped to where theta_d(theta) stays increasing (:attr:`valid_theta`).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    width: int = 640
    height: int = 480
    max_theta: float = math.pi / 2
    _k_array: np.ndarray = field(init=False, repr=False, compare=False)
    valid_theta: float = field(init=False, repr=False, compare=False)
    _table: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        k = tuple(float(v) for v in self.k)
        if len(k) != 4:
            raise ValueError(f"k: expected 4 coefficients k1..k4, got {len(k)} ({self.k!r})")
        object.__setattr__(self, "k", k)
        for name in ("fx", "fy", "cx", "cy", "max_theta"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number, got {value!r}")
            object.__setattr__(self, name, value)
        for name in ("fx", "fy", "max_theta"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if not all(math.isfinite(v) for v in k):
            raise ValueError(f"k: expected finite coefficients, got {k!r}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        karr = np.array(k, dtype=np.float64)
        karr.setflags(write=False)
        object.__setattr__(self, "_k_array", karr)
        object.__setattr__(
            self, "valid_theta", min(self.max_theta, monotonic_theta_limit(karr), math.pi)
        )
        object.__setattr__(self, "_table", inverse_table(karr, self.valid_theta))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name of the intrinsic matrix
        """Intrinsic matrix, shape (3, 3), float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """k1..k4 as a read-only array, shape (4,), float64 (``D`` for ``cv2.fisheye``)."""
        return self._k_array

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project camera-frame points, shape (N, 3) metres, to pixels (N, 2) and a mask (N,).

        The mask is False for points behind the camera or beyond :attr:`valid_theta`; it does
        not test the image bounds (see :meth:`in_image`).
        """
        points = check_last_dim(points, 3, "points")
        return project_points_kannala_brandt(
            points, self.fx, self.fy, self.cx, self.cy, self._k_array, self.valid_theta
        )

    def unproject(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit rays (N, 3) in the camera frame through pixels (N, 2), and a mask (N,)."""
        pixels = check_last_dim(pixels, 2, "pixels")
        return unproject_pixels_kannala_brandt(
            pixels, self.fx, self.fy, self.cx, self.cy, self._k_array, self.valid_theta, self._table
        )

    def in_image(self, pixels: np.ndarray) -> np.ndarray:
        """Whether pixels (..., 2) fall inside the image [-0.5, size - 0.5); shape (...)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        u, v = pixels[..., 0], pixels[..., 1]
        return (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)

    def in_lens(self, pixels: np.ndarray) -> np.ndarray:
        """Whether pixels (..., 2) lie within :attr:`valid_theta` of the optical axis, where
        :meth:`unproject` has a ray (the same test, without solving for the angle); shape (...)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        a = (pixels[..., 0] - self.cx) / self.fx
        b = (pixels[..., 1] - self.cy) / self.fy
        return np.sqrt(a * a + b * b) <= self._table[0][-1]  # theta_d(valid_theta)

    def with_intrinsics(
        self, fx: float, fy: float, cx: float, cy: float, width: int, height: int
    ) -> FisheyeCamera:
        """A camera with the same lens (k, max_theta) and other intrinsics and size."""
        return FisheyeCamera(fx, fy, cx, cy, self.k, width, height, self.max_theta)

    def to_dict(self) -> dict:
        """JSON-ready description (see ``docs/ARCHITECTURE.md`` for the schema)."""
        return {
            "model": "kannala_brandt",
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "k": list(self.k),
            "max_theta_deg": math.degrees(self.max_theta),
        }
