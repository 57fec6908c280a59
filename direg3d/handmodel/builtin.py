"""Generator of direg3d's built-in right hand (MANO's interface, our own geometry).

Run ``python -m direg3d.handmodel.builtin --out direg3d/assets/builtin_hand_v2.npz`` to rebuild
the committed asset. Everything is procedural and deterministic:

- Geometry: a palm (rounded-rectangle sweep from the wrist to the knuckle line), five finger
  tubes along straight rest-pose bones with hemispherical tips, and a thumb web. Each part is a
  closed, consistently oriented triangle surface; parts overlap at the knuckles, as skin over
  bone does (a z-buffer renders their union). Rest pose: hand flat, fingers straight along +x,
  palm normal +z, thumb on the -y side (a right hand).
- Proportions: bone lengths of the generic hand in DESIGN.md's reference table (UmeTrack's
  generic hand model, checked against HOT3D/UmeTrack user profiles) scaled by 0.97, so the mean
  hand length (wrist to middle fingertip) is 185 mm, the mean of adult men (about 194 mm) and
  women (about 178 mm) in ANSUR II (Gordon et al., 2014, US Army anthropometric survey).
- Shape space: 10 blend shapes, each the central difference of the generator for one
  anthropometric factor at +/- one standard deviation, so beta ~ N(0, I) samples adult
  variation. Standard deviations: overall size 5.0 % (with the finger and palm length factors,
  hand length varies by about 6 %, as ANSUR II's does); palm width 4 %; palm length 3 %; finger
  length 3.5 %; thumb length 4 %; finger thickness 7 %; palm thickness 7 %; index-to-ring
  length ratio 3 % (digit ratio spread, Manning et al., 1998); little finger length 4 %; finger
  spread 6 %.
- Skinning: each vertex follows its own chain (palm: wrist; finger: wrist -> three joints),
  blended across each joint over 35 % of the shorter adjacent bone with a smoothstep, so weights
  change smoothly; the palm's knuckle region takes up to 30 % of the proximal finger joints.
- Joint regressor: each joint is the mean of one vertex ring centred on it (exact at every
  shape, by the ring's symmetry); keypoints add the five fingertip (tube pole) vertices.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from direg3d.handmodel.skeleton import FINGERS, NUM_JOINTS, Joint

GENERATOR_VERSION = 2
#: v2: the same mesh as v1 with right-handed joint frames (kinematics.joint_frames), so its
#: poses curl a right hand's fingers toward its palm; v1 curled them like a left hand's.
TEMPLATE_ID = "direg3d-builtin-hand-v2"
#: Hand templates no model may run on any more, and why (checkpoints and ONNX files name theirs).
RETIRED_TEMPLATES = {
    "direg3d-builtin-hand-v1": (
        "the built-in hand v1 curled its fingers like a left hand (its joint frames were "
        "mirrored), so a model trained on it mistakes real right hands for their mirror images"
    ),
}
SHAPE_NAMES = (
    "size",
    "palm_width",
    "palm_length",
    "finger_length",
    "thumb_length",
    "finger_thickness",
    "palm_thickness",
    "index_ring_ratio",
    "little_length",
    "finger_spread",
)
#: One standard deviation of each factor (relative), see the module docstring.
SHAPE_SIGMAS = np.array([0.05, 0.04, 0.03, 0.035, 0.04, 0.07, 0.07, 0.03, 0.04, 0.06])
THUMB_PRONATION = np.radians(70.0)
PALM_NORMAL = np.array([0.0, 0.0, 1.0])

_SCALE = 0.97
# DESIGN.md reference table, mm: wrist->MCP, MCP->PIP, PIP->DIP, DIP->tip
_FINGER_MM = {
    "index": (99.1, 37.9, 24.3, 22.4),
    "middle": (95.7, 42.9, 27.5, 25.0),
    "ring": (90.6, 39.0, 26.6, 24.4),
    "little": (86.5, 30.7, 20.3, 22.0),
}
_THUMB_MM = (81.9, 33.8, 24.6)  # wrist->MCP, MCP->IP, IP->tip
_MCP_Y = {"index": -0.026, "middle": -0.007, "ring": 0.011, "little": 0.027}
_FAN_DEG = {"index": -4.0, "middle": 0.0, "ring": 4.0, "little": 9.0}
_RADIUS = {"index": 0.0088, "middle": 0.0092, "ring": 0.0086, "little": 0.0076, "thumb": 0.0105}
#: Order of the fingertip vertices in the asset (MANO's: thumb, index, middle, ring, little).
TIP_ORDER = ("thumb", "index", "middle", "ring", "little")
_N_AROUND_FINGER = 10
_N_AROUND_PALM = 16


@dataclass
class _Part:
    vertices: np.ndarray  # (n, 3)
    faces: np.ndarray  # (f, 3) local indices
    weights: np.ndarray  # (n, 16)
    rings: dict  # joint -> local vertex indices of its ring
    tip: int | None = None


def sweep(
    centres: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    ru: np.ndarray,
    rv: np.ndarray,
    n_around: int,
    exponent: float,
    start_pole: np.ndarray,
    end_pole: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube: rings (R) of ``n_around`` vertices, closed by a pole at each end.

    Vertex order: start pole, rings, end pole. Faces wind counter-clockwise seen from outside
    when (axis_u, axis_v, direction of travel) is right-handed.
    """
    phi = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    cu = np.sign(c) * np.abs(c) ** exponent
    sv = np.sign(s) * np.abs(s) ** exponent
    rings = (
        centres[:, None, :]
        + (ru[:, None] * cu[None, :])[..., None] * axis_u[:, None, :]
        + (rv[:, None] * sv[None, :])[..., None] * axis_v[:, None, :]
    )
    n_rings = centres.shape[0]
    verts = np.concatenate([start_pole[None], rings.reshape(-1, 3), end_pole[None]])
    faces = []
    ring = lambda r, k: 1 + r * n_around + (k % n_around)  # noqa: E731
    for k in range(n_around):
        faces.append((0, ring(0, k + 1), ring(0, k)))
    for r in range(n_rings - 1):
        for k in range(n_around):
            a, b = ring(r, k), ring(r, k + 1)
            c2, d = ring(r + 1, k), ring(r + 1, k + 1)
            faces.append((a, b, d))
            faces.append((a, d, c2))
    last = verts.shape[0] - 1
    for k in range(n_around):
        faces.append((last, ring(n_rings - 1, k), ring(n_rings - 1, k + 1)))
    return verts, np.array(faces, dtype=np.int64)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _chain_weights(a: np.ndarray, joints: tuple[int, ...], stops: list[float], widths: list[float]):
    """Weights (n, 16) along a chain root -> joints[0] -> joints[1] -> joints[2]."""
    w = np.zeros((a.shape[0], NUM_JOINTS))
    t = [_smoothstep((a - (s - h)) / (2 * h)) for s, h in zip(stops, widths, strict=True)]
    w[:, 0] = 1.0 - t[0]
    for i, j in enumerate(joints):
        nxt = t[i + 1] if i + 1 < len(t) else 0.0
        w[:, j] = t[i] - nxt
    return w


def _finger(name: str, base: np.ndarray, direction: np.ndarray, lengths, radius: float) -> _Part:
    """A finger tube from just behind ``base`` (the MCP or CMC joint) to the fingertip."""
    d = direction / np.linalg.norm(direction)
    v = PALM_NORMAL - d * np.dot(PALM_NORMAL, d)
    if name == "thumb":
        c, s = np.cos(THUMB_PRONATION), np.sin(THUMB_PRONATION)
        v = c * v + s * np.cross(d, v)
    v /= np.linalg.norm(v)
    u = np.cross(v, d)  # (u, v, d) right-handed
    l1, l2, l3 = lengths
    stops = [0.0, l1, l1 + l2]
    r_tip = 0.82 * radius
    total = l1 + l2 + l3
    cap_c = total - r_tip
    # ring positions along the bone (arc length from the base joint) and radii
    start = -0.55 * radius
    pos = [
        start + 0.12 * radius,
        start + 0.4 * radius,
        0.0,
        l1 / 3,
        2 * l1 / 3,
        l1,
        l1 + l2 / 2,
        l1 + l2,
        l1 + l2 + 0.45 * (cap_c - l1 - l2),
        cap_c,
        cap_c + r_tip * np.sin(np.radians(35)),
        cap_c + r_tip * np.sin(np.radians(65)),
    ]
    pos = np.array(pos)
    taper = np.interp(pos, [start, 0.0, total], [0.92, 1.0, 0.82]) * radius
    cap = np.ones_like(pos)
    cap[-2:] = np.cos(np.radians([35, 65]))
    cap[0], cap[1] = 0.55, 0.85
    r_u = taper * cap
    r_v = 0.88 * taper * cap  # fingers are a little flatter palmar-dorsally
    centres = base + pos[:, None] * d
    n = len(pos)
    verts, faces = sweep(
        centres,
        np.tile(u, (n, 1)),
        np.tile(v, (n, 1)),
        r_u,
        r_v,
        _N_AROUND_FINGER,
        1.0,
        base + (start - 0.05 * radius) * d,
        base + total * d,
    )
    a = (verts - base) @ d
    joints = FINGERS[name]
    widths = [0.6 * radius, 0.35 * min(l1, l2), 0.35 * min(l2, l3)]
    w = _chain_weights(a, joints, stops, widths)
    ring_of = lambda r: 1 + r * _N_AROUND_FINGER + np.arange(_N_AROUND_FINGER)  # noqa: E731
    rings = {joints[0]: ring_of(2), joints[1]: ring_of(5), joints[2]: ring_of(7)}
    return _Part(verts, faces, w, rings, tip=verts.shape[0] - 1)


def _skeleton(f: np.ndarray) -> dict:
    """Rest-pose joint positions and finger directions for shape factors ``f`` (10,)."""
    size, palm_w, palm_l, finger_l, thumb_l = f[0], f[1], f[2], f[3], f[4]
    ratio, little_l, spread = f[7], f[8], f[9]
    s = _SCALE * size / 1000.0
    out = {}
    for name, (wm, p1, p2, p3) in _FINGER_MM.items():
        y = _MCP_Y[name] * _SCALE * size * palm_w
        reach = wm * s * palm_l
        x = np.sqrt(max(reach**2 - y**2, 1e-6))
        k = finger_l
        if name == "index":
            k *= np.sqrt(ratio)
        elif name == "ring":
            k /= np.sqrt(ratio)
        elif name == "little":
            k *= little_l
        ang = np.radians(_FAN_DEG[name] * spread)
        d = np.array([np.cos(ang), np.sin(ang), 0.0])
        out[name] = (np.array([x, y, 0.0]), d, (p1 * s * k, p2 * s * k, p3 * s * k))
    # thumb: CMC near the wrist on the radial side, bone pointing out and slightly palmar
    cmc = np.array([0.020, -0.017, 0.010]) * _SCALE * size * np.array([palm_l, palm_w, 1.0])
    d = np.array([np.cos(np.radians(-40)), np.sin(np.radians(-40)), 0.18])
    d /= np.linalg.norm(d)
    wm, t1, t2 = _THUMB_MM
    # metacarpal length so that wrist -> MCP matches the table
    b = np.dot(cmc, d)
    meta = -b + np.sqrt(b * b - (cmc @ cmc - (wm * s * palm_l) ** 2))
    out["thumb"] = (cmc, d, (meta, t1 * s * thumb_l, t2 * s * thumb_l))
    return out


def _palm(f: np.ndarray, skel: dict) -> _Part:
    size, palm_w, palm_t = f[0], f[1], f[6]
    k = _SCALE * size
    mcp = {n: skel[n][0] for n in ("index", "middle", "ring", "little")}
    ys = np.array([mcp[n][1] for n in ("index", "middle", "ring", "little")])
    xs = np.array([mcp[n][0] for n in ("index", "middle", "ring", "little")])
    half_w_end = 0.5 * (ys[-1] - ys[0]) + 0.0095 * k * palm_w
    half_w_wrist = 0.029 * k * palm_w
    half_t = 0.0135 * k * palm_t
    y_end = 0.5 * (ys[0] + ys[-1])
    x_start = -0.012 * k
    # ring parameters along the palm: planar rings up to x_mid, then warped to the knuckle arc
    x_mid = 0.4 * xs.min()
    t = np.array([0.0, 0.35, 0.7, 1.0])
    ring_x = np.concatenate([[x_start + 0.004 * k, 0.0], x_mid * (0.5 + 0.5 * t[1:3]), [x_mid]])
    warp = np.array([0.33, 0.66, 0.9, 1.0])
    n_planar = ring_x.shape[0]
    n_rings = n_planar + warp.shape[0]
    centres = np.zeros((n_rings, 3))
    centres[:n_planar, 0] = ring_x
    ru = np.empty(n_rings)
    rv = np.empty(n_rings)
    frac_planar = np.clip(ring_x / xs.mean(), 0, 1)
    ru[:n_planar] = half_w_wrist + (half_w_end - half_w_wrist) * frac_planar
    rv[:n_planar] = half_t * (1.05 - 0.1 * frac_planar)
    ru[:n_planar][0] *= 0.8
    rv[:n_planar][0] *= 0.8
    centres[:n_planar, 1] = y_end * frac_planar
    for i, wv in enumerate(warp):
        j = n_planar + i
        centres[j, 1] = y_end * (0.4 + 0.6 * wv)
        ru[j] = half_w_end * (1.0 if wv < 1 else 0.93)
        rv[j] = half_t * (0.95 if wv < 1 else 0.7)
    u_axis = np.tile([0.0, 1.0, 0.0], (n_rings, 1))
    v_axis = np.tile([0.0, 0.0, 1.0], (n_rings, 1))
    # (u, v, travel) = (y, z, x) is right-handed
    verts, faces = sweep(
        centres,
        u_axis,
        v_axis,
        ru,
        rv,
        _N_AROUND_PALM,
        0.55,
        np.array([x_start, 0.0, 0.0]),
        np.array([0.0, y_end, 0.0]),
    )
    # warp the distal rings (and the end pole) onto the knuckle arc x_end(y)
    x_end_of = lambda y: np.interp(y, ys, xs) - 0.004 * k  # noqa: E731
    idx = np.arange(verts.shape[0])
    ring_id = (idx - 1) // _N_AROUND_PALM
    for i, wv in enumerate(warp):
        sel = ring_id == n_planar + i
        sel[0] = sel[-1] = False
        verts[sel, 0] = x_mid + wv * (x_end_of(verts[sel, 1]) - x_mid)
    verts[-1, 0] = x_end_of(y_end) + 0.003 * k
    # weights: wrist, with the knuckle region pulled toward the nearest finger's MCP joint
    w = np.zeros((verts.shape[0], NUM_JOINTS))
    w[:, 0] = 1.0
    names = ("index", "middle", "ring", "little")
    nearest = np.argmin(np.abs(verts[:, 1:2] - ys[None, :]), axis=1)
    closeness = _smoothstep((verts[:, 0] - (x_end_of(verts[:, 1]) - 0.02 * k)) / (0.02 * k))
    for fi, name in enumerate(names):
        sel = nearest == fi
        j = FINGERS[name][0]
        w[sel, j] = 0.3 * closeness[sel]
        w[sel, 0] -= w[sel, j]
    ring_wrist = 1 + 1 * _N_AROUND_PALM + np.arange(_N_AROUND_PALM)
    return _Part(verts, faces, w, {Joint.WRIST: ring_wrist})


def _web(f: np.ndarray, skel: dict) -> _Part:
    """Thumb web: a flat tube from the thumb's metacarpal to the index MCP."""
    cmc, d, (meta, _, _) = skel["thumb"]
    thumb_mid = cmc + 0.75 * meta * d
    index_mcp = skel["index"][0] - np.array([0.012, 0.0, 0.0]) * _SCALE * f[0]
    axis = index_mcp - thumb_mid
    length = np.linalg.norm(axis)
    axis /= length
    v = PALM_NORMAL - axis * np.dot(PALM_NORMAL, axis)
    v /= np.linalg.norm(v)
    u = np.cross(v, axis)
    t = np.linspace(0.12, 0.88, 6)
    centres = thumb_mid + (t * length)[:, None] * axis
    half = 0.5 * length
    prof = np.sqrt(1 - (2 * t - 1) ** 2)
    ru = 0.45 * half * prof + 0.004
    rv = 0.0065 * _SCALE * f[0] * f[6] * prof + 0.002
    verts, faces = sweep(
        centres,
        np.tile(u, (6, 1)),
        np.tile(v, (6, 1)),
        ru,
        rv,
        _N_AROUND_FINGER,
        0.8,
        thumb_mid,
        index_mcp,
    )
    a = np.clip((verts - thumb_mid) @ axis / length, 0, 1)
    w = np.zeros((verts.shape[0], NUM_JOINTS))
    w[:, Joint.THUMB1] = 0.55 * (1 - a)
    w[:, Joint.INDEX1] = 0.15 * a
    w[:, 0] = 1.0 - w[:, Joint.THUMB1] - w[:, Joint.INDEX1]
    return _Part(verts, faces, w, {})


def build_parts(factors: np.ndarray) -> list[_Part]:
    """All parts of the hand for shape factors (10,) (1.0 = mean)."""
    skel = _skeleton(factors)
    parts = [_palm(factors, skel), _web(factors, skel)]
    for name in TIP_ORDER:
        base, d, lengths = skel[name]
        radius = _RADIUS[name] * _SCALE * factors[0] * factors[5]
        parts.append(_finger(name, base, d, lengths, radius))
    return parts


def _vertices(factors: np.ndarray) -> np.ndarray:
    return np.concatenate([p.vertices for p in build_parts(factors)])


def build_builtin_hand() -> dict[str, np.ndarray]:
    """All arrays of the built-in hand asset (see ``HandModel`` for their meaning)."""
    mean = np.ones(len(SHAPE_NAMES))
    parts = build_parts(mean)
    offsets = np.cumsum([0] + [p.vertices.shape[0] for p in parts])
    verts = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets[:-1], strict=True)])
    weights = np.concatenate([p.weights for p in parts])
    n_v = verts.shape[0]
    reg = np.zeros((NUM_JOINTS, n_v))
    for p, o in zip(parts, offsets[:-1], strict=True):
        for j, ring in p.rings.items():
            reg[int(j), o + ring] = 1.0 / len(ring)
    assert (reg.sum(1) > 0.999).all(), "every joint needs a regressor ring"
    tips = {TIP_ORDER[i]: int(offsets[2 + i] + parts[2 + i].tip) for i in range(5)}
    shapedirs = np.zeros((n_v, 3, len(SHAPE_NAMES)))
    for i, sigma in enumerate(SHAPE_SIGMAS):
        plus, minus = mean.copy(), mean.copy()
        plus[i] += sigma
        minus[i] -= sigma
        shapedirs[:, :, i] = 0.5 * (_vertices(plus) - _vertices(minus))
    part_id = np.concatenate([np.full(p.vertices.shape[0], i) for i, p in enumerate(parts)])
    return {
        "v_template": verts,
        "faces": faces,
        "weights": weights,
        "j_regressor": reg,
        "shapedirs": shapedirs,
        "tip_vertices": np.array([tips[n] for n in TIP_ORDER]),
        "part_id": part_id,
        "generator_version": np.array(GENERATOR_VERSION),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Rebuild the built-in hand asset.")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    from direg3d.handmodel.model import HandModel

    model = HandModel.from_arrays(build_builtin_hand(), TEMPLATE_ID, pca_poses=True)
    model.save(args.out)
    print(f"wrote {args.out}: {model.num_vertices} vertices, {model.faces.shape[0]} faces")


if __name__ == "__main__":
    main()
