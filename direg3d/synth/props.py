"""What a camera sees besides hands: forearms (bare or in a sleeve) and simple objects, held or
in the way. Meshes in the rig frame, rendered by ``synth.render`` with the hands; only the hand
meshes are labelled, so a forearm or an object hides keypoints but never makes a box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg3d.handmodel.builtin import sweep
from direg3d.handmodel.kinematics import rodrigues


@dataclass(frozen=True, eq=False)
class Prop:
    """A surface that is not a hand.

    Attributes
    ----------
    vertices : np.ndarray, (V, 3) float64, metres, rig frame
    faces : np.ndarray, (F, 3) int64
    albedo : np.ndarray, (V,) float64
        Albedo, or with ``skin`` a factor of the owner's skin albedo.
    specular : float
        Specular strength (with ``skin``: a factor of the skin's).
    owner : int
        Index of the hand it belongs to (a forearm, a sleeve), or -1 (an object): a keypoint
        behind its own forearm at about its depth still counts as visible.
    skin : bool
        Shaded with the owner's skin (a bare forearm).
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray
    specular: float
    owner: int = -1
    skin: bool = False


@dataclass(frozen=True)
class PropOptions:
    """How often forearms wear sleeves and frames hold objects."""

    forearm_p: float = 0.97
    sleeve_p: float = 0.45
    object_p: float = 0.22


def _tube(
    centres: np.ndarray, u: np.ndarray, v: np.ndarray, ru: np.ndarray, rv: np.ndarray, n: int = 12
) -> tuple[np.ndarray, np.ndarray]:
    return sweep(
        centres,
        np.broadcast_to(u, centres.shape),
        np.broadcast_to(v, centres.shape),
        ru,
        rv,
        n,
        1.0,
        centres[0],
        centres[-1],
    )


def _arm_radii(t: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Half width and half thickness (metres) of a forearm at distances ``t`` from the wrist:
    widening over its first 20 cm (x hand size) from the wrist's 25 x 16 mm."""
    grow = np.clip(t / (0.2 * size), 0.0, 1.0)
    return (0.025 + 0.009 * grow) * size, (0.016 + 0.011 * grow) * size


def forearm(
    rng: np.random.Generator,
    wrist: np.ndarray,
    axes: np.ndarray,
    size: float,
    owner: int,
    options: PropOptions,
) -> list[Prop]:
    """A forearm from the wrist of a right hand (and a sleeve over it at times).

    Parameters
    ----------
    wrist : (3,) rig frame, metres
    axes : (3, 3) the hand's finger direction, little-finger side and palm normal (columns)
    size : hand size / the mean hand's (arms scale with hands)
    """
    f, side, normal = axes[:, 0], axes[:, 1], axes[:, 2]
    # wrist flexion (about the side axis) and deviation (about the palm normal), in degrees
    flex = np.radians(np.clip(rng.normal(0.0, 25.0), -65.0, 65.0))
    dev = np.radians(np.clip(rng.normal(5.0, 10.0), -20.0, 30.0))
    d = -(rodrigues(side * flex) @ rodrigues(normal * dev) @ f)
    u = side - d * (side @ d)
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    length = rng.uniform(0.22, 0.32) * size
    t = np.array([-0.012, 0.0, 0.02, 0.05, 0.09, 0.14, 0.2, 0.26]) * size
    t = np.append(t, max(length, t[-1] + 0.01))
    centres = wrist + t[:, None] * d
    ru, rv = _arm_radii(t, size)
    ru[0] *= 0.9
    rv[0] *= 0.9
    verts, faces = _tube(centres, u, v, ru, rv)
    tone = 1.0 + 0.04 * rng.standard_normal(verts.shape[0])
    props = [Prop(verts, faces, tone * rng.uniform(0.92, 1.05), 0.6, owner, skin=True)]
    if rng.random() < options.sleeve_p:
        start = rng.uniform(0.02, 0.16) * size
        ts = np.linspace(start, t[-1], 6)
        cs = wrist + ts[:, None] * d
        extra = rng.uniform(0.006, 0.022)
        su, sv = _arm_radii(ts, size)
        sverts, sfaces = _tube(cs, u, v, su + extra, sv + extra)
        base = rng.uniform(0.05, 0.9)
        stripes = rng.random() < 0.3
        k = np.arange(sverts.shape[0])
        pattern = 1.0 + (0.25 * np.sign(np.sin(k * 0.7)) if stripes else 0.0)
        albedo = base * pattern * (1.0 + 0.06 * rng.standard_normal(sverts.shape[0]))
        props.append(Prop(sverts, sfaces, albedo, 0.0, owner))
    return props


def _sphere(radius: float, n: int = 10) -> tuple[np.ndarray, np.ndarray]:
    phi = np.linspace(0.0, np.pi, n + 2)[1:-1]
    centres = np.stack([np.zeros(n), np.zeros(n), -radius * np.cos(phi)], axis=1)
    r = radius * np.sin(phi)
    return sweep(
        centres,
        np.tile([1.0, 0.0, 0.0], (n, 1)),
        np.tile([0.0, 1.0, 0.0], (n, 1)),
        r,
        r,
        12,
        1.0,
        np.array([0.0, 0.0, -radius]),
        np.array([0.0, 0.0, radius]),
    )


def _box(sides: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = 0.5 * np.asarray(sides)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]
    )  # fmt: skip
    return corners, faces


def _cylinder(radius: float, length: float) -> tuple[np.ndarray, np.ndarray]:
    z = np.linspace(-0.5 * length, 0.5 * length, 4)
    centres = np.stack([np.zeros(4), np.zeros(4), z], axis=1)
    r = np.full(4, radius)
    return _tube(centres, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), r, r)


def scene_object(
    rng: np.random.Generator, palm: np.ndarray, normal: np.ndarray, cameras: np.ndarray
) -> Prop:
    """A sphere, box or cylinder held against the palm or floating between a camera and it.

    Parameters
    ----------
    palm : (3,) palm centre, rig frame; normal : (3,) its palm normal
    cameras : (K, 3) camera centres, rig frame
    """
    kind = rng.integers(3)
    if kind == 0:
        r = rng.uniform(0.02, 0.05)
        verts, faces = _sphere(r)
    elif kind == 1:
        sides = rng.uniform(0.02, 0.09, 3)
        r = 0.5 * sides.min()
        verts, faces = _box(sides)
    else:
        r = rng.uniform(0.01, 0.035)
        verts, faces = _cylinder(r, rng.uniform(0.08, 0.25))
    rot = rodrigues(rng.normal(0, 1, 3) * np.pi)
    if rng.random() < 0.5:  # held: against the palm
        centre = palm + normal * (r + 0.012)
    else:  # in the way of one camera
        cam = cameras[rng.integers(len(cameras))]
        centre = cam + (palm - cam) * rng.uniform(0.35, 0.8) + rng.normal(0, 0.03, 3)
    albedo = rng.uniform(0.1, 0.9) * (1.0 + 0.05 * rng.standard_normal(verts.shape[0]))
    return Prop(verts @ rot.T + centre, faces, albedo, float(rng.uniform(0.0, 0.2)))
