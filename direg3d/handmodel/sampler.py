"""Pose, shape and egocentric placement sampling for synthetic data, reproducible by seed.

Poses are drawn in anatomical angles (flexion, abduction, twist per joint, see
``skeleton.JointLimits``): a blend of one or two named archetypes with Gaussian perturbation,
or, for a share of samples, uniform within the joint limits; every sample is clipped to the
limits and converted to MANO's axis-angle pose with the model's joint frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg3d.handmodel.kinematics import angles_to_pose, matrix_to_rotvec
from direg3d.handmodel.skeleton import Joint, limits_array


def _archetype(mcp, pip, dip, thumb, spread=0.0, overrides=None) -> np.ndarray:
    """Angles (15, 3) in degrees: the same flexion for the four fingers, then overrides."""
    a = np.zeros((15, 3))
    fingers = {
        "index": (Joint.INDEX1, -1.0),
        "middle": (Joint.MIDDLE1, 0.0),
        "ring": (Joint.RING1, 0.6),
        "little": (Joint.LITTLE1, 1.2),
    }
    for j1, side in fingers.values():
        a[j1 - 1] = [mcp, spread * side, 0.0]
        a[j1] = [pip, 0.0, 0.0]
        a[j1 + 1] = [dip, 0.0, 0.0]
    a[Joint.THUMB1 - 1] = thumb[0]
    a[Joint.THUMB2 - 1] = thumb[1]
    a[Joint.THUMB3 - 1] = thumb[2]
    for joint, value in (overrides or {}).items():
        a[joint - 1] = value
    return a


_STRAIGHT = [0.0, 0.0, 0.0]
#: Named archetypes, anatomical angles in degrees (15 joints x flexion/abduction/twist).
ARCHETYPES: dict[str, np.ndarray] = {
    "open": _archetype(0, 0, 0, ([0, 30, 0], [0, 0, 0], [0, 0, 0]), spread=10),
    "relaxed": _archetype(25, 35, 20, ([10, 20, 10], [15, 0, 0], [15, 0, 0]), spread=4),
    "fist": _archetype(85, 100, 65, ([0, 15, 0], [45, 0, 0], [80, 0, 0])),
    "point": _archetype(
        85,
        100,
        65,
        ([0, 15, 0], [45, 0, 0], [70, 0, 0]),
        overrides={Joint.INDEX1: _STRAIGHT, Joint.INDEX2: [5, 0, 0], Joint.INDEX3: [5, 0, 0]},
    ),
    "pinch": _archetype(
        20,
        30,
        15,
        ([20, 15, 0], [15, 0, 0], [40, 0, 0]),
        overrides={Joint.INDEX1: [45, 0, 0], Joint.INDEX2: [55, 0, 0], Joint.INDEX3: [30, 0, 0]},
    ),
    "ok": _archetype(
        10,
        10,
        5,
        ([0, 25, -10], [45, 0, 0], [60, 0, 0]),
        spread=8,
        overrides={Joint.INDEX1: [50, 0, 0], Joint.INDEX2: [65, 0, 0], Joint.INDEX3: [40, 0, 0]},
    ),
    "thumbs_up": _archetype(85, 100, 65, ([-10, 35, 0], [0, 0, 0], [0, 0, 0])),
    "grasp_cylinder": _archetype(50, 60, 35, ([30, 35, 30], [20, 0, 0], [25, 0, 0])),
    "grasp_sphere": _archetype(35, 40, 25, ([25, 40, 30], [15, 0, 0], [20, 0, 0]), spread=12),
    "grasp_flat": _archetype(55, 10, 5, ([20, 30, 20], [10, 0, 0], [10, 0, 0])),
}


@dataclass(frozen=True)
class PoseSamplerOptions:
    """How poses are drawn.

    uniform_share: share of poses uniform within the limits; blend_share: share of archetype
    samples that blend two archetypes; noise_deg: perturbation SD (flexion, abduction, twist).
    """

    uniform_share: float = 0.15
    blend_share: float = 0.5
    noise_deg: tuple[float, float, float] = (9.0, 4.0, 2.0)


class PoseSampler:
    """Draws hand poses, shapes and egocentric placements for one hand model.

    Parameters
    ----------
    model : HandModel
        Supplies the joint frames (to convert angles to axis-angle) and the shape space.
    seed : int
    """

    def __init__(self, model, seed: int, options: PoseSamplerOptions | None = None) -> None:
        self.model = model
        self.options = options or PoseSamplerOptions()
        self.rng = np.random.default_rng(seed)
        self.limits = limits_array()  # (15, 3, 2) radians
        self.names = tuple(ARCHETYPES)
        self._arch = np.radians(np.stack([ARCHETYPES[n] for n in self.names]))

    def sample_angles(self, n: int) -> np.ndarray:
        """Anatomical angles (n, 15, 3) radians, inside the joint limits."""
        rng, opt = self.rng, self.options
        lo, hi = self.limits[..., 0], self.limits[..., 1]
        first = rng.integers(0, len(self.names), n)
        second = rng.integers(0, len(self.names), n)
        mix = np.where(rng.random(n) < opt.blend_share, rng.uniform(0, 1, n), 0.0)
        angles = (1 - mix)[:, None, None] * self._arch[first] + mix[:, None, None] * self._arch[
            second
        ]
        angles = angles + rng.normal(0, 1, (n, 15, 3)) * np.radians(opt.noise_deg)
        uniform = rng.random(n) < opt.uniform_share
        angles[uniform] = rng.uniform(lo, hi, (int(uniform.sum()), 15, 3))
        return np.clip(angles, lo, hi)

    def sample_poses(self, n: int) -> np.ndarray:
        """MANO axis-angle poses (n, 45) inside the limits."""
        return angles_to_pose(self.sample_angles(n), self.model.frames)

    def sample_shapes(self, n: int) -> np.ndarray:
        """Shape coefficients (n, B) ~ N(0, I): each is one SD of real adult variation.

        Clipped at 3 SD only to keep the mesh valid; the spread itself is never narrowed.
        """
        return np.clip(self.rng.normal(0.0, 1.0, (n, self.model.num_shape)), -3.0, 3.0)

    def sample_placements(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Egocentric right-hand placements in the rig frame (x right, y down, z forward).

        Wrist 0.2-0.7 m in front of the headset (85 %) or 0.7-1.0 m (15 %), mostly below eye
        level. Fingers point away from the right shoulder (45 %), anywhere (15 %), up, down or
        toward the headset (10 % each) or inward (10 %); the palm faces down (30 %), inward
        (25 %), up (10 %), toward the face (15 %) or any way (20 %).

        Returns
        -------
        orientation : (n, 3, 3)
            The hand's axes in the rig frame, as columns: finger direction, little-finger side
            and palm normal (``HandModel.rest_axes`` in the model frame).
        wrist : (n, 3) metres, rig frame.
        """
        rng = self.rng
        z = np.where(rng.random(n) < 0.85, rng.uniform(0.2, 0.7, n), rng.uniform(0.7, 1.0, n))
        x = rng.normal(0.08, 0.12, n)
        y = rng.normal(0.2, 0.12, n)  # below the eyes (+y is down)
        wrist = np.stack([x, y, z], axis=1)
        toward_face = -wrist / np.linalg.norm(wrist, axis=1, keepdims=True)
        shoulder = np.array([0.18, 0.30, -0.10])
        away = wrist - shoulder
        away /= np.linalg.norm(away, axis=1, keepdims=True)
        anywhere = rng.normal(0, 1, (n, 3))
        anywhere /= np.linalg.norm(anywhere, axis=1, keepdims=True)
        up, down, inward = np.array([0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0]), [-1.0, 0, 0]
        finger_mode = rng.choice(6, n, p=[0.45, 0.15, 0.10, 0.10, 0.10, 0.10])
        targets = np.stack(
            [away, anywhere, np.tile(up, (n, 1)), np.tile(down, (n, 1)), toward_face]
            + [np.tile(inward, (n, 1))]
        )
        f = targets[finger_mode, np.arange(n)]
        f = f + np.where(finger_mode[:, None] == 1, 0.0, rng.normal(0, 0.35, (n, 3)))
        f /= np.linalg.norm(f, axis=1, keepdims=True)
        palm_mode = rng.choice(5, n, p=[0.30, 0.25, 0.10, 0.15, 0.20])
        spare = rng.normal(0, 1, (n, 3))
        palm_targets = np.stack(
            [np.tile(down, (n, 1)), np.tile(inward, (n, 1)), np.tile(up, (n, 1)), toward_face]
            + [spare]
        )
        normal = palm_targets[palm_mode, np.arange(n)]
        normal = normal - f * np.einsum("ni,ni->n", normal, f)[:, None]
        # a target along the fingers gives no palm direction: any perpendicular one
        bad = np.linalg.norm(normal, axis=1) < 0.2
        normal[bad] = np.cross(f[bad], spare[bad] + [0.0, 0.0, 1e-3])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        roll = np.where(palm_mode == 4, 0.0, rng.normal(0, 0.35, n))
        side = np.cross(normal, f)  # the little finger's side of a right hand
        normal = np.cos(roll)[:, None] * normal + np.sin(roll)[:, None] * side
        orientation = np.stack([f, np.cross(normal, f), normal], axis=2)
        return orientation, wrist

    def sample_hands(self, n: int) -> dict[str, np.ndarray]:
        """Full right-hand parameters: global_orient (n, 3), pose (n, 45), shape (n, B),
        transl (n, 3), so that the wrist lands on a sampled egocentric placement."""
        pose = self.sample_poses(n)
        shape = self.sample_shapes(n)
        orientation, wrist = self.sample_placements(n)
        # MANO rotates about the wrist joint J0, then translates: transl = wrist - J0(shape)
        shaped = self.model.v_template + np.einsum("vcb,nb->nvc", self.model.shapedirs, shape)
        j0 = np.einsum("v,nvc->nc", self.model.j_regressor[0], shaped)
        return {
            "global_orient": matrix_to_rotvec(orientation @ self.model.rest_axes.T),
            "pose": pose,
            "shape": shape,
            "transl": wrist - j0,
        }
