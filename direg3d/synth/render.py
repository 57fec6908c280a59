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

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from direg3d.geometry import FisheyeCamera
from direg3d.synth.props import Prop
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
    """One hand's surface: albedo, its per-vertex variation, specular highlights, and its
    texture: palmar creases (at the finger joints and across the palm) darken by
    ``crease_depth``, nails brighten by ``nail_gain`` (and shine), and a smooth pattern of
    ``pattern_amplitude`` (wavelengths 3-12 mm, seeded by ``pattern_seed``) varies the skin."""

    albedo: float = 0.7
    variation: float = 0.05
    specular: float = 0.05
    shininess: float = 20.0
    crease_depth: float = 0.0
    nail_gain: float = 0.0
    pattern_amplitude: float = 0.0
    pattern_seed: int = 0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Skin:
        return cls(
            albedo=float(rng.uniform(0.35, 0.95)),
            variation=float(rng.uniform(0.0, 0.1)),
            specular=float(rng.uniform(0.0, 0.15)),
            shininess=float(rng.uniform(5, 40)),
            crease_depth=float(rng.uniform(0.08, 0.4)),
            nail_gain=float(rng.uniform(0.05, 0.35)),
            pattern_amplitude=float(rng.uniform(0.0, 0.08)),
            pattern_seed=int(rng.integers(2**31)),
        )


@dataclass(frozen=True, eq=False)
class HandTexture:
    """Per-vertex texture coordinates of a hand model (``hand_texture``), interpolated per pixel.

    rest : (V, 3) the rest pose in the hand's axes (finger, little side, palm normal), metres,
    from the wrist; joint : (V,) distance along its finger bone to the nearest finger joint
    (inf on the palm); nail : (V,) position along the distal bone (0 at the DIP, 1 at the tip;
    -1 elsewhere); palmar : (V,) rest normal . palm normal; palm_length : wrist -> middle MCP.
    """

    rest: np.ndarray
    joint: np.ndarray
    nail: np.ndarray
    palmar: np.ndarray
    palm_length: float


def hand_texture(model) -> HandTexture:
    """Texture coordinates of ``model`` (a ``HandModel``), from its rest pose's bones."""
    from direg3d.handmodel.skeleton import BONES, Keypoint

    _, kp = model.forward(np.zeros(3), np.zeros(45), np.zeros(model.num_shape), np.zeros(3))
    v = model.v_template
    axes = model.rest_axes
    normals = _outward_normals(v, model.faces)
    finger_bones = [b for b in BONES if b.parent != Keypoint.WRIST]
    tips = {Keypoint.THUMB_TIP, Keypoint.INDEX_TIP, Keypoint.MIDDLE_TIP, Keypoint.RING_TIP}
    tips.add(Keypoint.LITTLE_TIP)
    best = np.full(v.shape[0], np.inf)
    joint = np.full(v.shape[0], np.inf)
    nail = np.full(v.shape[0], -1.0)
    for b in finger_bones:
        a, c = kp[b.parent], kp[b.child]
        seg = c - a
        length = np.linalg.norm(seg)
        t = np.clip((v - a) @ seg / length**2, 0.0, 1.0)
        dist = np.linalg.norm(v - (a + t[:, None] * seg), axis=1)
        closer = dist < best
        best[closer] = dist[closer]
        tip = b.child in tips
        along = (v - a) @ seg / length
        to_joint = np.abs(along) if tip else np.minimum(np.abs(along), np.abs(length - along))
        joint[closer] = to_joint[closer]
        nail[closer] = np.where(tip, along[closer] / length, -1.0)
    # vertices nearer the palm's bones than any finger bone are palm
    palm_bones = [b for b in BONES if b.parent == Keypoint.WRIST]
    for b in palm_bones:
        a, c = kp[b.parent], kp[b.child]
        seg = c - a
        t = np.clip((v - a) @ seg / (seg @ seg), 0.0, 1.0)
        dist = np.linalg.norm(v - (a + t[:, None] * seg), axis=1)
        closer = dist < best
        best[closer] = dist[closer]
        joint[closer] = np.inf
        nail[closer] = -1.0
    return HandTexture(
        rest=(v - kp[Keypoint.WRIST]) @ axes,
        joint=joint,
        nail=nail,
        palmar=normals @ axes[:, 2],
        palm_length=float(np.linalg.norm(kp[Keypoint.MIDDLE_MCP] - kp[Keypoint.WRIST])),
    )


def _texture_factor(
    tex: HandTexture, skin: Skin, wts: np.ndarray, local: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and specular factors (n,) of n hand pixels of one hand (barycentric ``wts`` over
    the vertex indices ``local``)."""

    def lerp(a: np.ndarray) -> np.ndarray:
        return np.einsum("nk,nk->n", wts, a[local])

    palmar = lerp(tex.palmar)
    q = np.einsum("nk,nkc->nc", wts, tex.rest[local])
    joint = np.einsum("nk,nk->n", wts, np.where(np.isfinite(tex.joint), tex.joint, 1.0)[local])
    on_finger = np.isfinite(tex.joint[local]).all(axis=1)
    nail = lerp(tex.nail)
    # finger joint creases (palmar side), about 1 mm wide
    crease = on_finger * np.exp(-((joint / 0.0012) ** 2)) * np.clip(palmar * 1.5, 0.0, 1.0)
    # three palm creases (distal, proximal, thenar), lines in the palm's (finger, side) plane
    lp = tex.palm_length
    x, y = q[:, 0] / lp, q[:, 1] / lp
    lines = np.stack(
        [x - (0.78 - 0.25 * y), x - (0.62 + 0.12 * y), (y + 0.05) - 0.45 * (x - 0.45) ** 2 * 4]
    )
    palm = (~on_finger) & (x > 0.15) & (x < 0.95)
    width = 0.0015 / lp
    crease = crease + palm * np.exp(-((lines / width) ** 2)).max(0) * np.clip(palmar, 0.0, 1.0)
    # nails: the dorsal side of the distal phalanx, from 35 % to 95 % of it
    nail_w = (
        np.clip((nail - 0.35) / 0.08, 0.0, 1.0)
        * np.clip((0.97 - nail) / 0.05, 0.0, 1.0)
        * np.clip(-palmar * 2.0 - 0.6, 0.0, 1.0)
    )
    rng = np.random.default_rng(skin.pattern_seed)
    k = rng.normal(0, 1, (3, 3))
    k *= (2 * np.pi / rng.uniform(0.003, 0.012, 3))[:, None] / np.linalg.norm(k, axis=1)[:, None]
    phase = rng.uniform(0, 2 * np.pi, 3)
    pattern = np.sin(q @ k.T + phase).mean(1)
    albedo = (
        (1.0 - skin.crease_depth * np.clip(crease, 0.0, 1.0))
        * (1.0 + skin.nail_gain * nail_w)
        * (1.0 + skin.pattern_amplitude * pattern)
    )
    return albedo, 1.0 + 3.0 * nail_w


@dataclass(frozen=True, eq=False)
class RenderedView:
    """image (H, W) uint8; hand_id (H, W) int8: the hand mesh seen at each pixel (-1: none);
    owner (H, W) int8: the hand whose mesh, forearm or sleeve is seen (-1: none); depth (H, W)
    float32 metres (distance from the camera centre of whatever is seen, inf on background)."""

    image: np.ndarray
    hand_id: np.ndarray
    depth: np.ndarray
    owner: np.ndarray


def render_view(
    camera: FisheyeCamera,
    hands_cam: list[np.ndarray],
    faces: np.ndarray,
    skins: list[Skin],
    albedo_noise: list[np.ndarray],
    lighting: Lighting,
    background: np.ndarray,
    rng: np.random.Generator,
    props_cam: Sequence[Prop] = (),
    texture: HandTexture | None = None,
) -> RenderedView:
    """Render hands (vertices (V, 3) in this camera's frame, metres) and props (their vertices
    in this camera's frame too) over a background; ``texture``: the hand model's creases and
    nails (none without it)."""
    h, w = camera.height, camera.width
    n_hands = len(hands_cam)
    # one mesh of everything: the hands first, then the props
    meshes = [(v, faces) for v in hands_cam] + [(p.vertices, p.faces) for p in props_cam]
    offsets = np.cumsum([0] + [m[0].shape[0] for m in meshes])
    verts = np.concatenate([m[0] for m in meshes]) if meshes else np.zeros((0, 3))
    all_faces = (
        np.concatenate([m[1] + o for m, o in zip(meshes, offsets[:-1], strict=True)])
        if meshes
        else np.zeros((0, 3), np.int64)
    )
    face_mesh = (
        np.concatenate([np.full(m[1].shape[0], i, np.int32) for i, m in enumerate(meshes)])
        if meshes
        else np.zeros(0, np.int32)
    )
    zbuf = np.full((h, w), np.inf, np.float32)
    face_buf = np.full((h, w), -1, np.int32)
    bary = np.zeros((h, w, 2), np.float32)
    if meshes:
        pix, valid = camera.project(verts)
        rasterize(pix, np.linalg.norm(verts, axis=1), valid, all_faces, 0, zbuf, face_buf, bary)
    radiance = np.ascontiguousarray(background * lighting.background_level)
    covered = face_buf >= 0
    hand_id = np.full((h, w), -1, np.int8)
    owner = np.full((h, w), -1, np.int8)
    if covered.any():
        # flat indices into the C-contiguous (H, W) buffers: 4-5x cheaper than (ys, xs) pairs
        flat = np.flatnonzero(covered)
        fid = face_buf.reshape(-1)[flat]
        mesh = face_mesh[fid]
        is_hand = mesh < n_hands
        hand_id.reshape(-1)[flat[is_hand]] = mesh[is_hand]
        owners = np.array([*range(n_hands), *(p.owner for p in props_cam)], np.int8)
        owner.reshape(-1)[flat] = owners[mesh]
        tri = all_faces[fid]
        b = bary.reshape(-1, 2)[flat].astype(np.float64)
        wts = np.stack([1.0 - b[:, 0] - b[:, 1], b[:, 0], b[:, 1]], axis=1)
        normals = _outward_normals_meshes(verts, all_faces, face_mesh, len(meshes))
        p = np.einsum("nk,nkc->nc", wts, verts[tri])
        nrm = np.einsum("nk,nkc->nc", wts, normals[tri])
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
        dist = np.linalg.norm(p, axis=1)
        to_light = -p / dist[:, None]
        # interpolated normals can tilt away at silhouettes: shade them as grazing
        ndotl = np.clip(np.einsum("nc,nc->n", nrm, to_light), 0.0, 1.0)
        ndotd = np.clip(nrm @ np.asarray(lighting.light_dir), 0.0, 1.0)
        # per-vertex albedo and per-mesh specular and shininess
        vert_albedo, mesh_spec, mesh_shin = [], [], []
        for i in range(n_hands):
            vert_albedo.append(skins[i].albedo * (1.0 + albedo_noise[i]))
            mesh_spec.append(skins[i].specular)
            mesh_shin.append(skins[i].shininess)
        for prop in props_cam:
            skin = skins[prop.owner] if prop.skin and 0 <= prop.owner < n_hands else None
            vert_albedo.append(prop.albedo * (skin.albedo if skin else 1.0))
            mesh_spec.append(prop.specular * (skin.specular if skin else 1.0))
            mesh_shin.append(skin.shininess if skin else 10.0)
        alb = np.einsum("nk,nk->n", wts, np.concatenate(vert_albedo)[tri])
        spec = np.asarray(mesh_spec)[mesh]
        shin = np.asarray(mesh_shin)[mesh]
        if texture is not None:
            for i in range(n_hands):
                sel = np.nonzero(mesh == i)[0]
                if sel.size:
                    local = tri[sel] - offsets[i]
                    fa, fs = _texture_factor(texture, skins[i], wts[sel], local)
                    alb[sel] *= fa
                    spec[sel] *= fs
        near = lighting.emitter / (dist * dist)
        value = alb * (lighting.ambient + near * ndotl + lighting.directional * ndotd)
        value += spec * near * ndotl**shin
        radiance.reshape(-1)[flat] = value.astype(np.float32)  # a new array, not background
    img = _sensor(camera, radiance, lighting, rng)
    # the z-buffer is +inf wherever no face was drawn (rasterize writes depth and face together)
    return RenderedView(img, hand_id, zbuf, owner)


def _outward_normals_meshes(
    vertices: np.ndarray, faces: np.ndarray, face_mesh: np.ndarray, n_meshes: int
) -> np.ndarray:
    """:func:`_outward_normals` of several meshes concatenated into one (vertex sets disjoint),
    in one pass: each mesh's sign from its own signed volume."""
    tri = vertices[faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    sign = np.where(np.bincount(face_mesh, vol, minlength=n_meshes) >= 0, 1.0, -1.0)
    normals = vertex_normals(vertices, faces)
    vert_mesh = np.zeros(vertices.shape[0], np.int64)
    vert_mesh[faces[:, 0]] = face_mesh
    return normals * sign[vert_mesh][:, None]


def _outward_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Vertex normals pointing out of the surface, also for a mirrored (left) hand, whose
    reflected triangles wind the other way: the sign of the signed volume tells."""
    tri = vertices[faces]
    volume = np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    normals = vertex_normals(vertices, faces)
    return normals if volume >= 0 else -normals


def _unit_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """(h, w) float32 sensor noise: per pixel the sum of four uniform random bytes, centred
    (Irwin-Hall: a Gaussian within 3.5 SD, of variance 4 x (256^2 - 1) / 12).

    The bytes are those of ``rng.integers(0, 256, (4, h, w), dtype=np.uint8)``, which takes
    each 32-bit draw's bytes low first, drawn as 32-bit values: the same stream (a test pins
    it), 0.75 against 1.1-1.5 ms for a 640x480 view on the 2-core AVX2 AMD EPYC, where
    ``rng.standard_normal`` takes 3.1 ms."""
    words = rng.integers(0, 2**32, h * w, dtype=np.uint32, endpoint=False)
    planes = words.astype("<u4", copy=False).view(np.uint8).reshape(4, h, w)
    return planes.sum(0, dtype=np.uint16).astype(np.float32) - np.float32(510.0)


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
    unit = np.float32(12.0 / (4 * (256**2 - 1)))  # the variance of _unit_noise, folded in
    var = cv2.max(img, 0.0) * np.float32(lighting.shot_noise**2 * unit) + np.float32(
        lighting.read_noise**2 * unit
    )
    img = img + cv2.sqrt(var) * _unit_noise(rng, h, w)
    # floored at 1e-9, not 0: OpenCV's pow takes a slow path on zeros (5x slower on a dark frame)
    # and 1e-9 ** (1 / 2.4) is still 0 grey levels
    img = cv2.pow(np.clip(img, np.float32(1e-9), np.float32(1.0)), 1.0 / lighting.gamma)
    return cv2.convertScaleAbs(img, alpha=255.0)
