"""Grayscale fisheye frames of hands, as an HMD's IR tracking camera sees them.

Image formation, in linear radiance, per pixel:

    hand:        albedo (ambient + E max(n.l, 0) / d^2 + D max(n.L, 0)) + s E max(n.l, 0)^q / d^2
    background:  texture x background level (far from the emitter, so dim)

with the IR emitter E at the camera (near-field, falloff with distance squared), a random
directional light D from L, smooth shading (interpolated vertex normals), per-hand skin albedo
with per-vertex variation and specular s, q. Then the sensor: vignetting cos(theta)^v,
exposure, optional motion blur (a line kernel), a slight optical blur, shot and read noise,
gamma, 8-bit quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from direg3d.geometry import FisheyeCamera
from direg3d.synth.raster import rasterize, vertex_normals


@dataclass(frozen=True)
class Lighting:
    """One frame's light and sensor settings (shared by both views)."""

    emitter: float = 0.12
    ambient: float = 0.08
    directional: float = 0.15
    light_dir: tuple[float, float, float] = (0.3, -0.8, 0.5)
    background_level: float = 0.25
    exposure: float = 1.0
    gamma: float = 2.2
    read_noise: float = 0.01
    shot_noise: float = 0.02
    vignetting: float = 2.0
    blur_px: float = 0.0
    blur_angle: float = 0.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Lighting:
        d = rng.normal(0, 1, 3)
        return cls(
            emitter=float(rng.uniform(0.05, 0.2)),
            ambient=float(rng.uniform(0.0, 0.25)),
            directional=float(rng.uniform(0.0, 0.5)),
            light_dir=tuple(float(v) for v in d / np.linalg.norm(d)),
            background_level=float(rng.uniform(0.03, 0.35)),
            exposure=float(np.exp(rng.normal(0, 0.3))),
            gamma=float(rng.uniform(1.8, 2.4)),
            read_noise=float(rng.uniform(0.003, 0.02)),
            shot_noise=float(rng.uniform(0.005, 0.03)),
            vignetting=float(rng.uniform(0.5, 3.0)),
            blur_px=float(rng.uniform(2, 9)) if rng.random() < 0.25 else 0.0,
            blur_angle=float(rng.uniform(0, np.pi)),
        )


@dataclass(frozen=True)
class Skin:
    """One hand's surface: albedo, its per-vertex variation, and specular highlights."""

    albedo: float = 0.7
    variation: float = 0.05
    specular: float = 0.05
    shininess: float = 20.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Skin:
        return cls(
            albedo=float(rng.uniform(0.35, 0.95)),
            variation=float(rng.uniform(0.0, 0.1)),
            specular=float(rng.uniform(0.0, 0.15)),
            shininess=float(rng.uniform(5, 40)),
        )


@dataclass(frozen=True, eq=False)
class RenderedView:
    """image (H, W) uint8; hand_id (H, W) int8 (-1: background); depth (H, W) float32 metres
    (distance from the camera centre, inf on background)."""

    image: np.ndarray
    hand_id: np.ndarray
    depth: np.ndarray


def render_view(
    camera: FisheyeCamera,
    hands_cam: list[np.ndarray],
    faces: np.ndarray,
    skins: list[Skin],
    albedo_noise: list[np.ndarray],
    lighting: Lighting,
    background: np.ndarray,
    rng: np.random.Generator,
) -> RenderedView:
    """Render hands (vertices (V, 3) in this camera's frame, metres) over a background."""
    h, w = camera.height, camera.width
    zbuf = np.full((h, w), np.inf, np.float32)
    face_buf = np.full((h, w), -1, np.int32)
    bary = np.zeros((h, w, 2), np.float32)
    n_f = faces.shape[0]
    for i, verts in enumerate(hands_cam):
        pix, valid = camera.project(verts)
        rasterize(pix, np.linalg.norm(verts, axis=1), valid, faces, i * n_f, zbuf, face_buf, bary)
    radiance = background * lighting.background_level
    covered = face_buf >= 0
    hand_id = np.full((h, w), -1, np.int8)
    if covered.any():
        ys, xs = np.nonzero(covered)
        fid = face_buf[ys, xs]
        hand = fid // n_f
        hand_id[ys, xs] = hand
        local = faces[fid % n_f]
        b = bary[ys, xs].astype(np.float64)
        wts = np.stack([1.0 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], axis=1)
        all_verts = np.stack(hands_cam)  # (Hn, V, 3)
        normals = np.stack([_outward_normals(v, faces) for v in hands_cam])
        p = np.einsum("nk,nkc->nc", wts, all_verts[hand[:, None], local])
        nrm = np.einsum("nk,nkc->nc", wts, normals[hand[:, None], local])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        dist = np.linalg.norm(p, axis=1)
        to_light = -p / dist[:, None]
        ndotl = np.einsum("nc,nc->n", nrm, to_light)
        # interpolated normals can tilt away at silhouettes: shade them as grazing
        ndotl = np.clip(ndotl, 0.0, 1.0)
        ndotd = np.clip(nrm @ np.asarray(lighting.light_dir), 0.0, 1.0)
        noise = np.stack(albedo_noise)[hand[:, None], local]  # (n, 3) per-vertex variation
        alb = np.array([s.albedo for s in skins])[hand] * (1.0 + np.einsum("nk,nk->n", wts, noise))
        spec = np.array([s.specular for s in skins])[hand]
        shin = np.array([s.shininess for s in skins])[hand]
        near = lighting.emitter / (dist * dist)
        value = alb * (lighting.ambient + near * ndotl + lighting.directional * ndotd)
        value += spec * near * ndotl**shin
        radiance = radiance.copy()
        radiance[ys, xs] = value.astype(np.float32)
    img = _sensor(camera, radiance, lighting, rng)
    depth = np.where(covered, zbuf, np.inf).astype(np.float32)
    return RenderedView(img, hand_id, depth)


def _outward_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals pointing out of the surface, also for a mirrored (left) hand, whose
    reflected triangles wind the other way: the sign of the signed volume tells."""
    tri = vertices[faces]
    volume = np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    normals = vertex_normals(vertices, faces)
    return normals if volume >= 0 else -normals


def _sensor(
    camera: FisheyeCamera, radiance: np.ndarray, lighting: Lighting, rng: np.random.Generator
) -> np.ndarray:
    """Vignetting, exposure, blur, noise, gamma, quantisation (OpenCV ops on float32)."""
    h, w = radiance.shape
    # vignetting on a coarse grid (it is smooth), with the equidistant approximation of theta
    gv, gu = np.mgrid[0:h:8, 0:w:8].astype(np.float32)
    theta = np.minimum(np.hypot((gu - camera.cx) / camera.fx, (gv - camera.cy) / camera.fy), 1.55)
    gain = (np.cos(theta) ** lighting.vignetting * lighting.exposure).astype(np.float32)
    img = cv2.multiply(radiance, cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR))
    if lighting.blur_px > 0:
        n = int(np.ceil(lighting.blur_px)) | 1
        kernel = np.zeros((n, n), np.float32)
        c = n // 2
        dx, dy = np.cos(lighting.blur_angle), np.sin(lighting.blur_angle)
        a = (int(round(c - dx * c)), int(round(c - dy * c)))
        b = (int(round(c + dx * c)), int(round(c + dy * c)))
        cv2.line(kernel, a, b, 1.0, 1)
        img = cv2.filter2D(img, -1, kernel / kernel.sum())
    img = cv2.GaussianBlur(img, (3, 3), 0.6)  # optics
    # shot noise variance grows with the signal, read noise is constant
    var = cv2.max(img, 0.0) * np.float32(lighting.shot_noise**2) + np.float32(
        lighting.read_noise**2
    )
    noise = rng.standard_normal((h, w), dtype=np.float32)
    img = img + cv2.sqrt(var) * noise
    img = cv2.pow(np.clip(img, 0.0, 1.0), 1.0 / lighting.gamma)
    return cv2.convertScaleAbs(img, alpha=255.0)
