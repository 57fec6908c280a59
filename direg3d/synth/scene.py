"""Synthetic scenes: a rig drawn around the default HMD, 0-2 hands, lights, and a detector.

Left hands are right hands mirrored about the rig's x = 0 plane (the hand model is a right
hand, as MANO's is): a left hand's vertices are diag(-1, 1, 1) times a right hand's, placed at
the mirrored wrist position. Its stored parameters are those of that right hand.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from direg3d.geometry import FisheyeCamera, Rig, RigCamera, default_rig
from direg3d.geometry.transforms import make_transform, rotation_x, rotation_y, rotation_z
from direg3d.handmodel import HandModel, PoseSampler
from direg3d.handmodel.builtin import SHAPE_SIGMAS
from direg3d.handmodel.kinematics import rodrigues
from direg3d.synth.props import Prop, PropOptions, forearm, scene_object

RIG_MIRROR = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class RigDistribution:
    """Per-frame rig variation around a base rig, so that the metadata sees many lenses and
    mountings.

    Focal length x exp(N(0, focal_rel_sd)); principal point +N(0, principal_px_sd) px;
    k_i + N(0, k_sd[i]); resolution and the focal length's scale drawn from ``resolutions``
    (principal point re-centred: 640x480-class cameras and 1280x1024 ones of the same field of
    view); each camera's mounting rotated by N(0, sd) degrees of yaw and pitch (the cant toward
    the hands), then rolled about its optical axis: by any angle (the same for both cameras,
    plus N(0, roll_deg_sd)) with ``any_roll_p``, else by N(0, roll_deg_sd); baseline scaled to
    U(baseline_m).
    """

    focal_rel_sd: float = 0.06
    principal_px_sd: float = 6.0
    k_sd: tuple[float, float, float, float] = (0.012, 0.004, 0.0012, 0.0003)
    resolutions: tuple[tuple[int, int, float], ...] = (
        (640, 480, 1.0),
        (640, 400, 1.0),
        (720, 540, 1.12),
        (640, 512, 1.0),
        (1280, 1024, 2.1),
    )
    resolution_p: tuple[float, ...] = (0.55, 0.1, 0.1, 0.19, 0.06)
    yaw_deg_sd: float = 5.0
    pitch_deg_sd: float = 8.0
    roll_deg_sd: float = 2.0
    any_roll_p: float = 0.6
    baseline_m: tuple[float, float] = (0.06, 0.12)

    def sample(self, rng: np.random.Generator, base: Rig) -> Rig:
        res = self.resolutions[rng.choice(len(self.resolutions), p=self.resolution_p)]
        base_t = np.array([c.T_rig_cam[:3, 3] for c in base])
        centre = base_t.mean(0)
        span = np.linalg.norm(base_t[-1] - base_t[0])
        scale = rng.uniform(*self.baseline_m) / span if span > 0 else 1.0
        rig_roll = rng.uniform(0.0, 360.0) if rng.random() < self.any_roll_p else 0.0
        cams = []
        for c in base:
            cam = c.camera
            f = math.exp(rng.normal(0, self.focal_rel_sd)) * res[2]
            k = tuple(float(v + rng.normal(0, s)) for v, s in zip(cam.k, self.k_sd, strict=True))
            cx = (res[0] - 1) / 2 + rng.normal(0, self.principal_px_sd)
            cy = (res[1] - 1) / 2 + rng.normal(0, self.principal_px_sd)
            new = FisheyeCamera(cam.fx * f, cam.fy * f, cx, cy, k, res[0], res[1], cam.max_theta)
            jitter = rotation_y(math.radians(rng.normal(0, self.yaw_deg_sd))) @ rotation_x(
                math.radians(rng.normal(0, self.pitch_deg_sd))
            )
            roll = rotation_z(math.radians(rig_roll + rng.normal(0, self.roll_deg_sd)))
            t = centre + (c.T_rig_cam[:3, 3] - centre) * scale
            rot = jitter @ c.T_rig_cam[:3, :3] @ roll  # the roll is about the camera's own axis
            cams.append(RigCamera(c.name, new, make_transform(rot, t)))
        return Rig(tuple(cams), name=f"{base.name}-sampled")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DetectorSimulation:
    """The box a real detector would give, per hand per view.

    Tight box of the hand's visible pixels, squared with side x exp(N(log(padding), scale_sd)),
    centre shifted by N(0, centre_sd x side); missed below ``min_pixels`` visible pixels or at
    random with ``miss_p``; with ``truncate_p`` the box loses up to 35 % on one side first.
    """

    padding: float = 1.2
    scale_sd: float = 0.07
    centre_sd: float = 0.04
    min_pixels: int = 120
    miss_p: float = 0.02
    truncate_p: float = 0.04

    def detect(self, rng: np.random.Generator, mask: np.ndarray) -> np.ndarray | None:
        """Square box (4,) in raw-image pixels for a hand's visible mask, or None if missed."""
        count = int(mask.sum())
        if count < self.min_pixels or rng.random() < self.miss_p:
            return None
        cols, rows = np.nonzero(mask.any(axis=0))[0], np.nonzero(mask.any(axis=1))[0]
        x0, x1, y0, y1 = cols[0] - 0.5, cols[-1] + 0.5, rows[0] - 0.5, rows[-1] + 0.5
        if rng.random() < self.truncate_p:
            side = rng.integers(0, 4)
            cut = rng.uniform(0.1, 0.35)
            if side == 0:
                x0 += cut * (x1 - x0)
            elif side == 1:
                x1 -= cut * (x1 - x0)
            elif side == 2:
                y0 += cut * (y1 - y0)
            else:
                y1 -= cut * (y1 - y0)
        size = max(x1 - x0, y1 - y0) * math.exp(rng.normal(math.log(self.padding), self.scale_sd))
        cx = 0.5 * (x0 + x1) + rng.normal(0, self.centre_sd) * size
        cy = 0.5 * (y0 + y1) + rng.normal(0, self.centre_sd) * size
        return np.array([cx - size / 2, cy - size / 2, cx + size / 2, cy + size / 2])


@dataclass(frozen=True)
class SceneOptions:
    """Hands per frame: P(0, 1, 2) = hand_count_p; share of peripheral placements; with
    ``overlap_p`` a second hand is placed 7-13 cm from the first (the two overlap in the
    images); forearms, sleeves and objects as ``props`` says."""

    hand_count_p: tuple[float, float, float] = (0.04, 0.36, 0.60)
    periphery_share: float = 0.15
    min_wrist_gap_m: float = 0.07
    overlap_p: float = 0.15
    props: PropOptions = field(default_factory=PropOptions)


@dataclass(eq=False)
class SceneHand:
    side: str  # "right" | "left"
    params: dict[str, np.ndarray]  # right-hand model parameters (before the mirror for "left")
    vertices: np.ndarray  # (V, 3) rig frame
    keypoints: np.ndarray  # (21, 3) rig frame


@dataclass(eq=False)
class Scene:
    rig: Rig
    hands: list[SceneHand] = field(default_factory=list)
    props: list[Prop] = field(default_factory=list)  # forearms, sleeves, objects (rig frame)


def hand_axes(model: HandModel, global_orient: np.ndarray) -> np.ndarray:
    """A right hand's finger, little-side and palm-normal axes (3, 3 columns) in the rig frame."""
    return rodrigues(np.asarray(global_orient)) @ model.rest_axes


def hand_props(
    rng: np.random.Generator,
    model: HandModel,
    hand: SceneHand,
    owner: int,
    options: PropOptions,
) -> list[Prop]:
    """A hand's forearm (and sleeve), mirrored with the hand for a left one."""
    if rng.random() >= options.forearm_p:
        return []
    axes = hand_axes(model, hand.params["global_orient"])
    shape = np.asarray(hand.params["shape"])
    size = float(np.exp(np.clip(shape[0], -3, 3) * SHAPE_SIGMAS[0]))
    wrist = hand.keypoints[0] @ RIG_MIRROR if hand.side == "left" else hand.keypoints[0]
    props = forearm(rng, wrist, axes, size, owner, options)
    if hand.side == "left":
        props = [replace(p, vertices=p.vertices @ RIG_MIRROR) for p in props]
    return props


def sample_scene(
    rng: np.random.Generator,
    model: HandModel,
    rig: Rig | None = None,
    rig_distribution: RigDistribution | None = None,
    options: SceneOptions | None = None,
    base_rig: Rig | None = None,
) -> Scene:
    """One scene. ``rig`` fixes the rig (rig files from the command line); otherwise
    ``base_rig`` (None: the default rig) varied by ``rig_distribution``."""
    options = options or SceneOptions()
    if rig is None:
        base_rig = default_rig() if base_rig is None else base_rig
        rig = (rig_distribution or RigDistribution()).sample(rng, base_rig)
    sampler = PoseSampler(model, int(rng.integers(2**62)))
    n = int(rng.choice(3, p=options.hand_count_p))
    sides = ["right", "left"] if n == 2 else [("right", "left")[rng.integers(2)]] * n
    overlap = n == 2 and rng.random() < options.overlap_p
    j0 = model.j_regressor[0] @ model.v_template
    hands: list[SceneHand] = []
    for side in sides:
        for _ in range(10):  # keep two wrists apart (hands may still overlap in the image)
            p = sampler.sample_hands(1)
            if overlap and hands:
                # next to the first hand, in its (mirrored, for this side) right-hand space
                d = rng.normal(0, 1, 3)
                target = hands[0].keypoints[0] + d / np.linalg.norm(d) * rng.uniform(0.07, 0.13)
                shaped = model.v_template + model.shapedirs @ p["shape"][0]
                wrist_now = p["transl"][0] + model.j_regressor[0] @ shaped
                target = target @ RIG_MIRROR if side == "left" else target
                p["transl"] = p["transl"] + (target - wrist_now)
            elif rng.random() < options.periphery_share:
                # push toward the edge of the field of view, partly out of view at times
                wrist = p["transl"][0] + j0
                push = np.array([rng.normal(0.2, 0.15), rng.normal(0.05, 0.2), 0.0])
                p["transl"] = p["transl"] + push * np.array([1, 1, 0]) * (wrist[2] / 0.45)
            params = {k: v[0] for k, v in p.items()}
            verts, kps = model.forward(**params)
            if side == "left":
                verts, kps = verts @ RIG_MIRROR, kps @ RIG_MIRROR
            if all(
                np.linalg.norm(kps[0] - h.keypoints[0]) > options.min_wrist_gap_m for h in hands
            ):
                break
        hands.append(SceneHand(side, params, verts, kps))
    props: list[Prop] = []
    for i, hand in enumerate(hands):
        props += hand_props(rng, model, hand, i, options.props)
    if hands and rng.random() < options.props.object_p:
        hand = hands[rng.integers(len(hands))]
        axes = hand_axes(model, hand.params["global_orient"])
        normal = axes[:, 2] @ RIG_MIRROR if hand.side == "left" else axes[:, 2]
        palm = 0.5 * (hand.keypoints[0] + hand.keypoints[9])
        centres = np.array([c.T_rig_cam[:3, 3] for c in rig])
        props.append(scene_object(rng, palm, normal, centres))
    return Scene(rig, hands, props)
