"""Fuse regressed 3D keypoints with 2D keypoints' rays from one or two views.

The network's 3D heads regress each keypoint through fully connected layers; its 2D head
(``direg3d.model.keypoints2d``) reads the keypoints' pixels off the feature maps, which is more
precise across the image but says nothing about depth. Each keypoint X is re-estimated as the
maximum of a Gaussian product: the 3D prediction X0 with an isotropic scale sigma_3d, and for
each view v the ray from its centre c_v through the 2D keypoint, with an angular scale
sigma_v (radians) turned into metres at the keypoint's distance d_v:

    X = argmin |X - X0|^2 / sigma_3d^2 + sum_v |P_v (X - c_v)|^2 / (sigma_v d_v)^2,

P_v = I - r_v r_v^T projecting out the ray's direction. One view moves the keypoint across its
ray and keeps its depth (the scale ambiguity of a mono crop stays where it was); two views
triangulate it, weighted against the prediction. A 3x3 linear solve per keypoint.

Everything is in one frame (a crop's virtual camera, metres); rays are unit vectors from
:func:`crop_rays`. Why not fit the whole hand instead (a translation, or a similarity in
stereo, of the predicted hand onto the rays): the depth of such a fit is set by the hand's
extent against the rays' spread, which a shape error of ~1 cm across a ~9 cm hand throws off by
~10 %, worse than the network's own distance (measured, ``docs/ARCHITECTURE.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg3d.geometry._checks import check_shape
from direg3d.geometry.fisheye import monotonic_theta_limit, unproject_pixels_kannala_brandt


def crop_rays(pixels: np.ndarray, metadata: np.ndarray) -> np.ndarray:
    """Crop pixels -> unit rays in each crop's virtual camera frame.

    Parameters
    ----------
    pixels : np.ndarray, shape (N, K, 2)
        Crop pixels (DESIGN.md: ``(u - x0) / s``).
    metadata : np.ndarray, shape (N, 28)
        The raw (not normalised) metadata vectors: R_vc at [6:15], K' at [15:24], k at [24:28].

    Returns
    -------
    np.ndarray, shape (N, K, 3), float64
        Unit rays, virtual camera frame; NaN where a pixel lies outside the lens' valid angle.
    """
    px = check_shape(pixels, (None, None, 2), "pixels")
    meta = check_shape(metadata, (px.shape[0], 28), "metadata")
    out = np.empty(px.shape[:2] + (3,))
    for n in range(px.shape[0]):
        k_crop = meta[n, 15:24].reshape(3, 3)
        k = meta[n, 24:28]
        rays, _ = unproject_pixels_kannala_brandt(
            px[n],
            k_crop[0, 0],
            k_crop[1, 1],
            k_crop[0, 2],
            k_crop[1, 2],
            k,
            monotonic_theta_limit(k),
        )
        out[n] = rays @ meta[n, 6:15].reshape(3, 3).T  # p_v = R_vc p_c
    return out


def pixel_sigma_to_angle(sigma_px: np.ndarray, metadata: np.ndarray) -> np.ndarray:
    """Per-keypoint pixel scales (N, K) -> radians, through each crop's focal length (N, 28)
    (the equidistant model's dtheta / dpixel at the centre; the crops are small)."""
    meta = check_shape(metadata, (None, 28), "metadata")
    sigma = check_shape(sigma_px, (meta.shape[0], None), "sigma_px")
    return sigma / meta[:, 15, None]


@dataclass(frozen=True)
class RayView:
    """One view's 2D keypoints as rays, in the frame of the fusion.

    Attributes
    ----------
    centre : np.ndarray, shape (3,)
        The camera centre, metres.
    rays : np.ndarray, shape (K, 3)
        Unit rays from it; a non-finite ray is ignored.
    sigma : np.ndarray, shape (K,)
        Angular scale of each ray, radians (``inf`` ignores a keypoint).
    """

    centre: np.ndarray
    rays: np.ndarray
    sigma: np.ndarray


def fuse_keypoints(
    points: np.ndarray, sigma_3d: np.ndarray | float, views: list[RayView]
) -> np.ndarray:
    """Keypoints re-estimated from the 3D prediction and the views' rays (module docstring).

    Parameters
    ----------
    points : np.ndarray, shape (K, 3)
        The regressed keypoints X0, metres.
    sigma_3d : float or np.ndarray, shape (K,)
        Their error scale, metres (e.g. exp(logvar / 2) of the network's variance head).
    views : list of RayView
        One (mono) or two (stereo) views; none returns ``points``.

    Returns
    -------
    np.ndarray, shape (K, 3), float64
    """
    x0 = check_shape(points, (None, 3), "points")
    k = x0.shape[0]
    s3 = np.broadcast_to(np.asarray(sigma_3d, np.float64), (k,))
    if not (np.isfinite(s3).all() and (s3 > 0).all()):
        raise ValueError(f"sigma_3d: expected finite values > 0, got {s3.tolist()}")
    w0 = 1.0 / s3**2
    a = np.eye(3) * w0[:, None, None]
    b = x0 * w0[:, None]
    for i, v in enumerate(views):
        c = check_shape(v.centre, (3,), f"views[{i}].centre")
        r = check_shape(v.rays, (k, 3), f"views[{i}].rays")
        s = np.broadcast_to(check_shape(v.sigma, (k,), f"views[{i}].sigma"), (k,))
        ok = np.isfinite(r).all(-1) & np.isfinite(s) & (s > 0)
        r = np.where(ok[:, None], r, 0.0)
        d = np.maximum(np.linalg.norm(x0 - c, axis=1), 1e-3)
        w = np.where(ok, 1.0 / (np.where(ok, s, 1.0) * d) ** 2, 0.0)
        p = (np.eye(3) - r[:, :, None] * r[:, None, :]) * w[:, None, None]
        a = a + p
        b = b + p @ c
    return np.linalg.solve(a, b[..., None])[..., 0]


@dataclass(frozen=True)
class RayFusionSettings:
    """How the network's 2D keypoints refine its 3D ones (:func:`fuse_crops`, :func:`fuse_pairs`).

    Attributes
    ----------
    enabled : bool
        Off: the 3D heads' keypoints as they are.
    spread_scale : float
        A 2D keypoint's pixel scale is this times the 2D head's spread (its heatmap's RMS
        radius, pixels); measured on held-out training frames (``docs/ARCHITECTURE.md``).
    min_sigma_px : float
        Floor of that scale, pixels: no ray is trusted more than this.
    border_px : float
        2D keypoints within this many pixels of the crop's border are not used (the head's
        mean cannot leave the crop, so a keypoint outside it comes out there).
    """

    enabled: bool = True
    spread_scale: float = 0.5
    min_sigma_px: float = 0.5
    border_px: float = 4.0

    def __post_init__(self) -> None:
        for name in ("spread_scale", "min_sigma_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value}")
        if not 0 <= self.border_px < 64:
            raise ValueError(f"border_px: expected 0 <= value < 64, got {self.border_px}")


def _ray_views(
    keypoints_2d: np.ndarray, spread: np.ndarray, metadata: np.ndarray, settings: RayFusionSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Rays (N, 21, 3) and their angular scales (N, 21) (``inf`` for unused keypoints)."""
    px = check_shape(keypoints_2d, (None, None, 2), "keypoints_2d")
    spread = check_shape(spread, px.shape[:2], "keypoints_2d_spread")
    rays = crop_rays(px, metadata)
    lo, hi = settings.border_px, 128.0 - settings.border_px
    usable = ((px >= lo) & (px <= hi)).all(-1) & np.isfinite(spread) & np.isfinite(rays).all(-1)
    sigma_px = np.maximum(
        settings.spread_scale * np.where(usable, spread, 1.0), settings.min_sigma_px
    )
    sigma = pixel_sigma_to_angle(np.where(usable, sigma_px, np.inf), metadata)
    return rays, sigma


def keypoint_sigma(logvar: np.ndarray) -> np.ndarray:
    """The variance head's log-variance (N, 21) -> error scale exp(logvar / 2), metres."""
    return np.exp(0.5 * np.clip(np.asarray(logvar, np.float64), -20.0, 4.0))


def fuse_crops(
    keypoints: np.ndarray,
    logvar: np.ndarray,
    keypoints_2d: np.ndarray,
    spread: np.ndarray,
    metadata: np.ndarray,
    settings: RayFusionSettings | None = None,
) -> np.ndarray:
    """Mono: each crop's 3D keypoints moved onto its own 2D keypoints' rays.

    Parameters
    ----------
    keypoints : np.ndarray, shape (N, 21, 3)
        The mono head's keypoints, each crop's virtual camera frame, metres.
    logvar : np.ndarray, shape (N, 21)
        The variance head's output.
    keypoints_2d : np.ndarray, shape (N, 21, 2)
        The 2D head's keypoints, crop pixels.
    spread : np.ndarray, shape (N, 21)
        The 2D head's spread, pixels.
    metadata : np.ndarray, shape (N, 28)
        Raw metadata of the crops.

    Returns
    -------
    np.ndarray, shape (N, 21, 3), float64
    """
    settings = settings or RayFusionSettings()
    kps = check_shape(keypoints, (None, 21, 3), "keypoints")
    if not settings.enabled or kps.shape[0] == 0:
        return kps
    rays, sigma = _ray_views(keypoints_2d, spread, metadata, settings)
    s3 = keypoint_sigma(check_shape(logvar, kps.shape[:2], "logvar"))
    origin = np.zeros(3)
    return np.stack(
        [
            fuse_keypoints(kps[i], s3[i], [RayView(origin, rays[i], sigma[i])])
            for i in range(len(kps))
        ]
    )


def fuse_pairs(
    keypoints: np.ndarray,
    logvar: np.ndarray,
    pairs: np.ndarray,
    stereo: np.ndarray,
    keypoints_2d: np.ndarray,
    spread: np.ndarray,
    metadata: np.ndarray,
    settings: RayFusionSettings | None = None,
) -> np.ndarray:
    """Stereo: each pair's 3D keypoints triangulated from both crops' rays, weighted against them.

    Parameters
    ----------
    keypoints, logvar : np.ndarray, shapes (P, 21, 3) and (P, 21)
        The stereo head's outputs, in the pair's first crop's virtual camera frame.
    pairs : np.ndarray, shape (P, 2)
        Crop indices (a, b) of each pair into the crop arrays below.
    stereo : np.ndarray, shape (P, 12)
        Raw virtual-camera extrinsics: p_vb = R_ab p_va + t_ab.
    keypoints_2d, spread, metadata : np.ndarray, shapes (N, 21, 2), (N, 21), (N, 28)
        The crops' 2D head outputs and raw metadata.

    Returns
    -------
    np.ndarray, shape (P, 21, 3), float64
    """
    settings = settings or RayFusionSettings()
    kps = check_shape(keypoints, (None, 21, 3), "keypoints")
    if not settings.enabled or kps.shape[0] == 0:
        return kps
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    st = check_shape(stereo, (kps.shape[0], 12), "stereo")
    rays, sigma = _ray_views(keypoints_2d, spread, metadata, settings)
    s3 = keypoint_sigma(check_shape(logvar, kps.shape[:2], "logvar"))
    out = np.empty_like(kps)
    origin = np.zeros(3)
    for j, (a, b) in enumerate(pairs):
        r_ab, t_ab = st[j, :9].reshape(3, 3), st[j, 9:12]
        view_a = RayView(origin, rays[a], sigma[a])
        view_b = RayView(-r_ab.T @ t_ab, rays[b] @ r_ab, sigma[b])  # b's rays in a's frame
        out[j] = fuse_keypoints(kps[j], s3[j], [view_a, view_b])
    return out
