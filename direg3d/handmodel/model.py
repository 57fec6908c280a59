"""``HandModel``: a MANO-interface hand (built-in or official MANO) with NumPy forward kinematics.

Arrays (V vertices, F faces, B = 10 shape coefficients, MANO joint order):

=================  =============  ================================================================
v_template         (V, 3)         rest vertices at mean shape, metres, the hand's own frame
faces              (F, 3)         triangles, counter-clockwise seen from outside
weights            (V, 16)        skinning weights (rows sum to 1)
j_regressor        (16, V)        joints = j_regressor @ vertices
shapedirs          (V, 3, B)      shape blend shapes
posedirs           (V, 3, 135)    pose-corrective blend shapes, or None
tip_vertices       (5,)           fingertip vertices: thumb, index, middle, ring, little
hands_components   (45, 45)       pose PCA basis (rows), for PCA-coefficient poses
hands_mean         (45,)          mean pose of that PCA
=================  =============  ================================================================
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from direg3d.handmodel.kinematics import joint_frames, lbs, palm_frame
from direg3d.handmodel.skeleton import JOINT_PARENTS, KEYPOINT_SOURCE, NUM_JOINTS, hand_size

FORMAT_VERSION = 1
_ASSET = Path(__file__).resolve().parent.parent / "assets" / "builtin_hand_v2.npz"


def _check_batch(value: np.ndarray, size: int, name: str) -> np.ndarray:
    value = np.asarray(value, dtype=np.float64)
    if value.ndim == 0 or value.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got {value.shape}")
    return value


@dataclass(frozen=True, eq=False)
class HandModel:
    """A right hand with MANO's parameters: 3 + 45 pose, 10 shape, 3 translation.

    ``palm_normal`` (model frame) defaults to the one the rest pose's joints give a right hand,
    (thumb side) x (finger direction) (:func:`~direg3d.handmodel.kinematics.palm_frame`), so an
    official MANO file, whose hand lies in another orientation, gets its own. ``rest_axes``
    (3, 3): the rest pose's finger direction, little-finger side and palm normal (columns), which
    the pose sampler's placements rotate into the rig.
    """

    template_id: str
    v_template: np.ndarray
    faces: np.ndarray
    weights: np.ndarray
    j_regressor: np.ndarray
    shapedirs: np.ndarray
    tip_vertices: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    posedirs: np.ndarray | None = None
    palm_normal: np.ndarray | None = None
    thumb_pronation: float = float(np.radians(70.0))
    frames: np.ndarray = field(init=False, repr=False)
    rest_axes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        v = self.v_template.shape[0]
        checks = {
            "v_template": (self.v_template, (v, 3)),
            "weights": (self.weights, (v, NUM_JOINTS)),
            "j_regressor": (self.j_regressor, (NUM_JOINTS, v)),
            "tip_vertices": (self.tip_vertices, (5,)),
            "hands_components": (self.hands_components, (45, 45)),
            "hands_mean": (self.hands_mean, (45,)),
        }
        for name, (arr, shape) in checks.items():
            if arr.shape != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
        if self.shapedirs.ndim != 3 or self.shapedirs.shape[:2] != (v, 3):
            raise ValueError(f"shapedirs: expected shape ({v}, 3, B), got {self.shapedirs.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.max() >= v:
            raise ValueError(f"faces: expected (F, 3) indices below {v}, got {self.faces.shape}")
        joints = self.j_regressor @ self.v_template
        tips = self.v_template[self.tip_vertices]
        children = np.zeros((NUM_JOINTS, 3))
        for j in range(1, NUM_JOINTS):
            kids = np.nonzero(JOINT_PARENTS == j)[0]
            children[j] = joints[kids[0]] if kids.size else tips[_TIP_OF_JOINT[j]]
        axes = palm_frame(joints)
        if self.palm_normal is None:
            object.__setattr__(self, "palm_normal", axes[:, 2].copy())
        normal = np.asarray(self.palm_normal, dtype=np.float64)
        if normal.shape != (3,) or abs(float(np.linalg.norm(normal)) - 1.0) > 1e-3:
            raise ValueError(f"palm_normal: expected a unit vector (3,), got {self.palm_normal}")
        if float(normal @ axes[:, 2]) < 0.5:
            raise ValueError(
                f"palm_normal: {normal.tolist()} points away from the palm a right hand's joints "
                f"give ({axes[:, 2].round(3).tolist()}): the hand is a left hand or mislabelled"
            )
        object.__setattr__(self, "rest_axes", axes)
        frames = joint_frames(joints, children, normal, self.thumb_pronation)
        object.__setattr__(self, "frames", frames)

    # --------------------------------------------------------------- constructors
    @classmethod
    def default(cls) -> HandModel:
        """The built-in hand shipped with direg3d (``assets/builtin_hand_v2.npz``)."""
        return cls.load(_ASSET)

    @classmethod
    def from_mano(cls, path: str | Path | None = None, side: str = "right") -> HandModel:
        """An official MANO model (``MANO_RIGHT.pkl``), by path or ``$DIREG3D_MANO_DIR``.

        See :mod:`direg3d.handmodel.mano` for the safe loader.
        """
        from direg3d.handmodel.mano import load_mano

        if side != "right":
            raise ValueError(
                f"side: direg3d's hand model is a right hand (a left hand is its mirror image, "
                f"DESIGN.md), so load MANO_RIGHT.pkl; got side={side!r}"
            )
        if path is None:
            root = os.environ.get("DIREG3D_MANO_DIR")
            if not root:
                raise ValueError(
                    "path: no MANO file given and DIREG3D_MANO_DIR is not set; pass the path "
                    "of MANO_RIGHT.pkl or set DIREG3D_MANO_DIR to its folder"
                )
            path = Path(root) / f"MANO_{side.upper()}.pkl"
        return cls.from_arrays(load_mano(path, side), f"mano-{side}")

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, np.ndarray], template_id: str, pca_poses: bool = False
    ) -> HandModel:
        """Build from arrays; ``pca_poses`` derives the pose PCA from the pose sampler."""
        comps = arrays.get("hands_components")
        mean = arrays.get("hands_mean")
        base = cls(
            template_id=template_id,
            v_template=np.asarray(arrays["v_template"], float),
            faces=np.asarray(arrays["faces"], np.int64),
            weights=np.asarray(arrays["weights"], float),
            j_regressor=np.asarray(arrays["j_regressor"], float),
            shapedirs=np.asarray(arrays["shapedirs"], float),
            tip_vertices=np.asarray(arrays["tip_vertices"], np.int64),
            hands_components=np.eye(45) if comps is None else np.asarray(comps, float),
            hands_mean=np.zeros(45) if mean is None else np.asarray(mean, float),
            posedirs=None if arrays.get("posedirs") is None else np.asarray(arrays["posedirs"]),
        )
        if not pca_poses:
            return base
        from direg3d.handmodel.sampler import PoseSampler

        poses = PoseSampler(base, seed=0).sample_poses(20000)
        mean = poses.mean(0)
        _, _, vt = np.linalg.svd(poses - mean, full_matrices=False)
        return cls(**{**base._fields(), "hands_components": vt, "hands_mean": mean})

    def _fields(self) -> dict:
        names = (
            "template_id v_template faces weights j_regressor shapedirs tip_vertices "
            "hands_components hands_mean posedirs palm_normal thumb_pronation"
        ).split()
        return {n: getattr(self, n) for n in names}

    # --------------------------------------------------------------- persistence
    def save(self, path: str | Path) -> None:
        """Write the model as a compressed ``.npz`` (float32 arrays; metadata as JSON)."""
        arrays = {
            k: (v.astype(np.float32) if v.dtype.kind == "f" else v)
            for k, v in self._fields().items()
            if isinstance(v, np.ndarray)
        }
        meta = {
            "format_version": FORMAT_VERSION,
            "template_id": self.template_id,
            "thumb_pronation": self.thumb_pronation,
        }
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> HandModel:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: cannot read a hand model: {exc}") from None
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: format_version {meta.get('format_version')} unsupported")
        floats = {k: v.astype(np.float64) for k, v in arrays.items() if v.dtype.kind == "f"}
        ints = {k: v for k, v in arrays.items() if v.dtype.kind != "f"}
        return cls(
            template_id=meta["template_id"],
            thumb_pronation=float(meta["thumb_pronation"]),
            **{**floats, **ints},
        )

    # --------------------------------------------------------------- properties
    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_shape(self) -> int:
        return int(self.shapedirs.shape[2])

    # --------------------------------------------------------------- forward
    def mean_hand_size(self) -> float:
        """Sum of the 20 bone lengths (metres) of the mean shape in the rest pose: the scale a
        network trained on this model's shape prior assumes for a hand seen by one camera."""
        _, kp = self.forward(np.zeros(3), np.zeros(45), np.zeros(self.num_shape), np.zeros(3))
        return float(hand_size(kp))

    def pose_from_pca(self, coefficients: np.ndarray) -> np.ndarray:
        """PCA coefficients (..., C), C <= 45 -> axis-angle pose (..., 45)."""
        c = np.asarray(coefficients, dtype=np.float64)
        return c @ self.hands_components[: c.shape[-1]] + self.hands_mean

    def forward(
        self,
        global_orient: np.ndarray,
        pose: np.ndarray,
        shape: np.ndarray,
        transl: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Posed hand.

        Parameters
        ----------
        global_orient : (..., 3) axis-angle of the wrist, radians
        pose : (..., 45) axis-angle of joints 1..15 (MANO order), radians
        shape : (..., 10) shape coefficients
        transl : (..., 3) metres

        Returns
        -------
        vertices : (..., V, 3) and keypoints : (..., 21, 3), metres, keypoints in DESIGN.md's
        order. The wrist rotates about the wrist joint, then ``transl`` is added.
        """
        go = _check_batch(global_orient, 3, "global_orient")
        pose = _check_batch(pose, 45, "pose")
        shape = _check_batch(shape, self.num_shape, "shape")
        transl = _check_batch(transl, 3, "transl")
        batch = np.broadcast_shapes(
            go.shape[:-1], pose.shape[:-1], shape.shape[:-1], transl.shape[:-1]
        )
        full = np.concatenate(
            [np.broadcast_to(go, (*batch, 3)), np.broadcast_to(pose, (*batch, 45))], axis=-1
        ).reshape(*batch, NUM_JOINTS, 3)
        shape = np.broadcast_to(shape, (*batch, self.num_shape))
        verts, joints = lbs(
            shape,
            full,
            self.v_template,
            self.shapedirs,
            self.posedirs,
            self.j_regressor,
            JOINT_PARENTS,
            self.weights,
        )
        transl = np.broadcast_to(transl, (*batch, 3))[..., None, :]
        verts = verts + transl
        joints = joints + transl
        stacked = np.concatenate([joints, verts[..., self.tip_vertices, :]], axis=-2)
        return verts, stacked[..., KEYPOINT_SOURCE, :]

    __call__ = forward


#: For joints without a child joint (the distal ones), which fingertip (TIP order) they point to.
_TIP_OF_JOINT = {3: 1, 6: 2, 9: 4, 12: 3, 15: 0}
