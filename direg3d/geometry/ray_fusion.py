"""Fuse regressed 3D keypoints with 2D keypoints' rays from one or two views.

The network's 3D heads regress each keypoint through fully connected layers; its 2D head
(``direg3d.model.keypoints2d``) reads the keypoints' pixels off the feature maps, which keep the
image's layout, and says nothing about depth. Each keypoint X is re-estimated as the maximum of
a Gaussian product: the 3D prediction X0 with an isotropic scale sigma_3d, and for each view v
the ray from its centre c_v through the 2D keypoint, with an angular scale sigma_v (radians)
turned into metres at the keypoint's distance d_v; the scales decide, keypoint by keypoint,
how far a ray pulls (a 2D keypoint whose heatmap is spread out barely moves its 3D one):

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
from functools import lru_cache

import numpy as np

from direg3d.geometry._checks import check_shape
from direg3d.geometry.fisheye import _solve_theta, inverse_table, monotonic_theta_limit


@lru_cache(maxsize=64)
def _lens_inverse(k: tuple[float, ...]) -> tuple[float, tuple[np.ndarray, np.ndarray]]:
    """A lens' valid angle (:func:`monotonic_theta_limit`) and its inverse table (Newton's start
    by interpolation, so it ends in two or three steps), memoised: a rig has one or two lenses,
    and the search over 20,001 angles would cost more than the rest of a frame's fusion."""
    limit = monotonic_theta_limit(np.asarray(k))
    table = inverse_table(np.asarray(k), limit)
    for a in table:
        a.flags.writeable = False
    return limit, table


def crop_rays(pixels: np.ndarray, metadata: np.ndarray) -> np.ndarray:
    """Crop pixels -> unit rays in each crop's virtual camera frame.

    Vectorised over crops (the runtime calls it once per frame): each crop's own K' normalises
    its pixels, and the fisheye module's Newton solver inverts theta_d(theta) once per distinct
    lens (k1..k4), within its valid angle (:func:`monotonic_theta_limit`, memoised).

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
    fx, cx, fy, cy = (meta[:, i, None] for i in (15, 17, 19, 20))
    a = (px[..., 0] - cx) / fx
    b = (px[..., 1] - cy) / fy
    theta_d = np.sqrt(a * a + b * b)
    k = meta[:, 24:28]
    if (k == k[0]).all():  # one lens (the usual rig): one solve
        limit, table = _lens_inverse(tuple(k[0].tolist()))
        theta = _solve_theta(theta_d, k[0], limit, table)
    else:  # a rig has one or two lenses; crops of one share theirs
        theta = np.empty_like(theta_d)
        lenses, lens_of = np.unique(k, axis=0, return_inverse=True)
        for i, lens in enumerate(lenses):
            rows = lens_of.reshape(-1) == i
            limit, table = _lens_inverse(tuple(lens.tolist()))
            theta[rows] = _solve_theta(theta_d[rows], lens, limit, table)
    valid = theta >= 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(theta_d > 1e-300, np.sin(theta) / theta_d, 1.0)
    rays = np.stack([ratio * a, ratio * b, np.cos(theta)], axis=-1)
    rays[~valid] = np.nan
    return np.einsum("nij,nkj->nki", meta[:, 6:15].reshape(-1, 3, 3), rays)  # p_v = R_vc p_c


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


def _fuse_stacked(
    x0: np.ndarray, sigma_3d: np.ndarray, centres: np.ndarray, rays: np.ndarray, sigma: np.ndarray
) -> np.ndarray:
    """:func:`fuse_keypoints` for M hands of V views each at once, one batched 3x3 solve.

    x0 (M, K, 3), sigma_3d (M, K), centres (M, V, 3), rays (M, V, K, 3), sigma (M, V, K) (a
    view a hand lacks: ``inf`` sigma). With P_v = I - r r^T the normal equations are
    ``(w0 + sum w_v) I - sum w_v r r^T`` times X = ``w0 X0 + sum w_v (c_v - r (r . c_v))``.
    """
    ok = np.isfinite(rays).all(-1) & np.isfinite(sigma) & (sigma > 0)
    r = np.where(ok[..., None], rays, 0.0)
    d = np.maximum(np.linalg.norm(x0[:, None] - centres[:, :, None], axis=-1), 1e-3)
    w = np.where(ok, 1.0 / (np.where(ok, sigma, 1.0) * d) ** 2, 0.0)  # (M, V, K)
    w0 = 1.0 / sigma_3d**2
    wr = w[..., None] * r
    a = -np.einsum("mvki,mvkj->mkij", wr, r)
    diag = np.arange(3)
    a[..., diag, diag] += (w0 + w.sum(1))[..., None]
    c = centres[:, :, None]
    b = w0[..., None] * x0 + (w[..., None] * c - wr * (r * c).sum(-1, keepdims=True)).sum(1)
    return np.linalg.solve(a, b[..., None])[..., 0]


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
    if not views:
        return np.array(x0, np.float64)
    for i, v in enumerate(views):
        check_shape(v.centre, (3,), f"views[{i}].centre")
        check_shape(v.rays, (k, 3), f"views[{i}].rays")
        check_shape(v.sigma, (k,), f"views[{i}].sigma")
    stacked = (np.stack([getattr(v, f) for v in views])[None] for f in ("centre", "rays", "sigma"))
    return _fuse_stacked(x0[None], s3[None], *stacked)[0]


@dataclass(frozen=True)
class RayFusionSettings:
    """How the network's 2D keypoints refine its 3D ones (:func:`fuse_frame`).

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
    spread_scale: float = 2.0
    min_sigma_px: float = 0.5
    border_px: float = 4.0

    def __post_init__(self) -> None:
        for name in ("spread_scale", "min_sigma_px"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value}")
        if not 0 <= self.border_px < 64:
            raise ValueError(f"border_px: expected 0 <= value < 64, got {self.border_px}")


def ray_views(
    keypoints_2d: np.ndarray, spread: np.ndarray, metadata: np.ndarray, settings: RayFusionSettings
) -> tuple[np.ndarray, np.ndarray]:
    """The 2D head's keypoints (N, 21, 2) as rays (N, 21, 3) in each crop's virtual frame and
    their angular scales (N, 21), radians (``inf`` for keypoints not to use)."""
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
    keypoints: np.ndarray, logvar: np.ndarray, views: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Mono: each crop's 3D keypoints moved onto its own 2D keypoints' rays.

    Parameters
    ----------
    keypoints : np.ndarray, shape (N, 21, 3)
        The mono head's keypoints, each crop's virtual camera frame, metres.
    logvar : np.ndarray, shape (N, 21)
        The variance head's output.
    views : (np.ndarray, np.ndarray)
        :func:`ray_views` of the same crops.

    Returns
    -------
    np.ndarray, shape (N, 21, 3), float64
        The fused keypoints, each crop's virtual camera frame.
    """
    kps = check_shape(keypoints, (None, 21, 3), "keypoints")
    rays, sigma = views
    s3 = keypoint_sigma(check_shape(logvar, kps.shape[:2], "logvar"))
    return _fuse_stacked(kps, s3, np.zeros((len(kps), 1, 3)), rays[:, None], sigma[:, None])


def _crop_views(rays: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The crops' own views for :func:`_fuse_stacked`, two slots each (the second empty, inf
    sigma, so crops and pairs stack): centres (N, 2, 3), rays (N, 2, K, 3), sigma (N, 2, K)."""
    n, k = rays.shape[:2]
    centres = np.zeros((n, 2, 3))
    all_rays = np.zeros((n, 2, k, 3))
    all_rays[:, 0] = rays
    all_sigma = np.full((n, 2, k), np.inf)
    all_sigma[:, 0] = sigma
    return centres, all_rays, all_sigma


def _pair_views(
    rays: np.ndarray, sigma: np.ndarray, pairs: np.ndarray, stereo: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs' two views in each pair's first crop's virtual frame, for
    :func:`_fuse_stacked`: centres (P, 2, 3) (a's at the origin, b's at -R_ab^T t_ab), rays
    (P, 2, K, 3) (b's turned by R_ab^T), sigma (P, 2, K), from the crops' rays and sigma and the
    raw extrinsics (P, 12) (p_vb = R_ab p_va + t_ab)."""
    a, b = pairs[:, 0], pairs[:, 1]
    r_ab, t_ab = stereo[:, :9].reshape(-1, 3, 3), stereo[:, 9:12]
    centres = np.zeros((len(pairs), 2, 3))
    centres[:, 1] = -np.einsum("pji,pj->pi", r_ab, t_ab)
    rays_b = np.einsum("pkj,pji->pki", rays[b], r_ab)
    return centres, np.stack([rays[a], rays_b], 1), np.stack([sigma[a], sigma[b]], 1)


def fuse_pairs(
    keypoints: np.ndarray,
    logvar: np.ndarray,
    pairs: np.ndarray,
    stereo: np.ndarray,
    views: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    """Stereo: each pair's 3D keypoints triangulated from both crops' rays, weighted against them.

    Parameters
    ----------
    keypoints, logvar : np.ndarray, shapes (P, 21, 3) and (P, 21)
        The stereo head's outputs, in the pair's first crop's virtual camera frame.
    pairs : np.ndarray, shape (P, 2)
        Crop indices (a, b) of each pair into the crops of ``views``.
    stereo : np.ndarray, shape (P, 12)
        Raw virtual-camera extrinsics: p_vb = R_ab p_va + t_ab.
    views : (np.ndarray, np.ndarray)
        :func:`ray_views` of the crops.

    Returns
    -------
    np.ndarray, shape (P, 21, 3), float64
        The fused keypoints in each pair's first crop's virtual camera frame.
    """
    kps = check_shape(keypoints, (None, 21, 3), "keypoints")
    s3 = keypoint_sigma(check_shape(logvar, kps.shape[:2], "logvar"))
    rays, sigma = views
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    st = check_shape(stereo, (kps.shape[0], 12), "stereo")
    return _fuse_stacked(kps, s3, *_pair_views(rays, sigma, pairs, st))


def fuse_frame(
    outputs: dict[str, np.ndarray],
    metadata: np.ndarray,
    pairs: np.ndarray,
    stereo: np.ndarray,
    settings: RayFusionSettings | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One batch's crops and pairs fused with its 2D keypoints' rays (computed once for both).

    Parameters
    ----------
    outputs : dict
        The network's outputs by their ONNX names: ``keypoints``, ``logvar``, ``pair_keypoints``,
        ``pair_logvar``, ``keypoints_2d``, ``keypoints_2d_spread``.
    metadata : np.ndarray, shape (N, 28)
        Raw metadata of the crops.
    pairs, stereo : np.ndarray, shapes (P, 2) and (P, 12)
        The pairs' crop indices and raw virtual-camera extrinsics.
    settings : RayFusionSettings, optional

    Returns
    -------
    keypoints, pair_keypoints : np.ndarray, shapes (N, 21, 3) and (P, 21, 3)
        Fused, in the same frames as the network's; the outputs themselves when the fusion is
        off or the network has no 2D head.
    """
    settings = settings or RayFusionSettings()
    kps, pair_kps = outputs["keypoints"], outputs["pair_keypoints"]
    if not settings.enabled or "keypoints_2d" not in outputs or not len(kps):
        return kps, pair_kps
    rays, sigma = ray_views(
        outputs["keypoints_2d"], outputs["keypoints_2d_spread"], metadata, settings
    )
    # the crops and the pairs in one batched solve
    ab = np.asarray(pairs, np.int64).reshape(-1, 2)
    st = check_shape(stereo, (len(pair_kps), 12), "stereo")
    views = zip(_crop_views(rays, sigma), _pair_views(rays, sigma, ab, st), strict=True)
    x0 = np.concatenate([check_shape(kps, (None, rays.shape[1], 3), "keypoints"), pair_kps])
    logvar = np.concatenate([outputs["logvar"], outputs["pair_logvar"]])
    fused = _fuse_stacked(x0, keypoint_sigma(logvar), *(np.concatenate(v) for v in views))
    n = len(kps)
    return fused[:n], fused[n:]
