"""``HandLayer``: the torch twin of ``HandModel.forward`` (stateless, differentiable, exportable).

Every model constant is a registered buffer, so ``.to()`` and ONNX export carry them; the
skinning constants are derived from the hand model in the layout the skinning reads and kept
out of ``state_dict`` (the hand model is their source); all parameters go to ``forward``. Only operators that onnxruntime runs (MatMul, Sin, Cos,
Gather, Concat...) appear in the exported graph; the kinematic chain is unrolled (16 joints).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from direg3d.handmodel.model import HandModel
from direg3d.handmodel.skeleton import JOINT_PARENTS, KEYPOINT_SOURCE, NUM_JOINTS


def batch_rodrigues(rotvec: torch.Tensor) -> torch.Tensor:
    """Axis-angle (N, 3) -> rotation matrices (N, 3, 3) (Rodrigues' formula)."""
    angle = torch.sqrt((rotvec * rotvec).sum(-1, keepdim=True) + 1e-16)  # (N, 1)
    axis = rotvec / angle
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=1).reshape(rotvec.shape[0], 3, 3)
    s = torch.sin(angle).unsqueeze(-1)
    c = torch.cos(angle).unsqueeze(-1)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).unsqueeze(0)
    return eye + s * k + (1.0 - c) * torch.bmm(k, k)


def _tree_levels(parents: np.ndarray) -> list[list[int]]:
    """Joints grouped by depth, each level ordered like its parents (MANO: 1, 5, 5, 5)."""
    levels = [[0]]
    while True:
        nxt = [int(j) for p in levels[-1] for j in np.nonzero(parents == p)[0] if j != 0]
        if not nxt:
            return levels
        levels.append(nxt)


#: skinning constants that checkpoints written before the layer derived them still hold
_STORED_CONSTANTS = ("v_template", "shapedirs", "posedirs", "j_regressor", "lbs_weights")


def _drop_stored_constants(module, state_dict, prefix, *args) -> None:
    """Load-state-dict pre-hook: such a checkpoint's copies of the hand model's constants are
    dropped (the layer takes them from its hand model, which the checkpoint names)."""
    for name in _STORED_CONSTANTS:
        state_dict.pop(prefix + name, None)


class HandLayer(nn.Module):
    """MANO-style skinning layer for a ``HandModel``.

    Parameters
    ----------
    hand_model : HandModel
    use_pca : bool
        If True, ``forward``'s ``pose`` holds ``num_pca`` PCA coefficients instead of 45
        axis-angle values.
    num_pca : int
    dtype : torch.dtype
    """

    def __init__(
        self,
        hand_model: HandModel,
        use_pca: bool = False,
        num_pca: int = 45,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__()
        if not 1 <= num_pca <= 45:
            raise ValueError(f"num_pca: expected 1..45, got {num_pca}")
        self.use_pca = use_pca
        self.num_pca = num_pca
        self.template_id = hand_model.template_id
        self.num_shape = hand_model.num_shape
        self.num_vertices = hand_model.num_vertices
        self.parents = [int(p) for p in JOINT_PARENTS]
        levels = _tree_levels(JOINT_PARENTS)
        for a, b in zip(levels[:-1], levels[1:], strict=True):
            if [self.parents[j] for j in b] != list(a) and len(a) > 1:
                raise ValueError("kinematic tree: each level's joints must follow their parents")
        self.levels = [torch.as_tensor(lv, dtype=torch.long) for lv in levels[1:]]
        flat = [j for lv in levels for j in lv]
        self.register_buffer("level_order", torch.as_tensor(np.argsort(flat), dtype=torch.long))
        parent_index = np.array([max(p, 0) for p in JOINT_PARENTS])
        self.register_buffer("parent_index", torch.as_tensor(parent_index, dtype=torch.long))
        t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
        # the skinning constants, in the layout the skinning below reads; derived from the hand
        # model, so not stored in checkpoints (``_drop_stored_constants``)
        keep = lambda name, a: self.register_buffer(name, t(a), persistent=False)  # noqa: E731
        v, b = hand_model.num_vertices, hand_model.num_shape
        # joints are linear in the shape: J(b) = J_reg v_template + (J_reg shapedirs) b, so the
        # exported graph regresses 16 joints from B coefficients instead of 778 vertices
        keep("j_template", hand_model.j_regressor @ hand_model.v_template)
        j_dirs = np.einsum("jv,vck->jck", hand_model.j_regressor, hand_model.shapedirs)
        keep("j_shapedirs", j_dirs.reshape(-1, b))
        # coordinate-major, (3 V, B): the skinning works on (N, 3, V) arrays, whose products
        # broadcast over contiguous rows of V vertices in onnxruntime
        keep("v_template_t", hand_model.v_template.T)
        keep("shapedirs_t", hand_model.shapedirs.transpose(1, 0, 2).reshape(3 * v, b))
        if hand_model.posedirs is not None:
            keep("posedirs_t", hand_model.posedirs.transpose(1, 0, 2).reshape(3 * v, 135))
        else:
            self.register_buffer("posedirs_t", None, persistent=False)
        keep("lbs_weights_t", hand_model.weights.T)
        self.register_load_state_dict_pre_hook(_drop_stored_constants)
        self.register_buffer("hands_components", t(hand_model.hands_components[:num_pca]))
        self.register_buffer("hands_mean", t(hand_model.hands_mean))
        self.register_buffer(
            "tip_vertices", torch.as_tensor(hand_model.tip_vertices, dtype=torch.long)
        )
        self.register_buffer("keypoint_source", torch.as_tensor(KEYPOINT_SOURCE, dtype=torch.long))

    def forward(
        self,
        global_orient: torch.Tensor,
        pose: torch.Tensor,
        shape: torch.Tensor,
        transl: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed hands.

        Parameters
        ----------
        global_orient : (N, 3) wrist axis-angle, radians
        pose : (N, 45) axis-angle of joints 1..15, or (N, num_pca) PCA coefficients
        shape : (N, B) shape coefficients
        transl : (N, 3) metres

        Returns
        -------
        vertices : (N, V, 3), keypoints : (N, 21, 3), metres, DESIGN.md keypoint order.
        """
        if not torch.jit.is_tracing() and (global_orient.dim() != 2 or global_orient.shape[1] != 3):
            raise ValueError(f"global_orient: expected (N, 3), got {tuple(global_orient.shape)}")
        return self._skin(batch_rodrigues(global_orient), pose, shape, transl=transl)

    def forward_rotated(
        self,
        rotation: torch.Tensor,
        pose: torch.Tensor,
        shape: torch.Tensor,
        wrist: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed hands turned by ``rotation`` about the wrist joint, with the wrist joint at
        ``wrist``: what the network regresses (a rotation matrix, not an axis-angle).

        Equal to ``forward`` with that rotation as ``global_orient`` and ``transl`` = ``wrist``
        minus the shaped wrist joint. The rotation and the position go into the 16 joint
        transforms before skinning, so no per-vertex operation follows it.

        ``rotation`` is (N, 3, 3) rotation matrices and ``wrist`` (N, 3) metres; ``pose``,
        ``shape`` and the returned vertices and keypoints are as in ``forward``.
        """
        if not torch.jit.is_tracing() and (rotation.dim() != 3 or rotation.shape[1:] != (3, 3)):
            raise ValueError(f"rotation: expected (N, 3, 3), got {tuple(rotation.shape)}")
        return self._skin(rotation, pose, shape, wrist=wrist)

    def _check(self, n: int, pose: torch.Tensor, shape: torch.Tensor) -> None:
        want = self.num_pca if self.use_pca else 45
        if pose.dim() != 2 or pose.shape[1] != want:
            raise ValueError(f"pose: expected shape (N, {want}), got {tuple(pose.shape)}")
        if shape.dim() != 2 or shape.shape[1] != self.num_shape:
            raise ValueError(f"shape: expected (N, {self.num_shape}), got {tuple(shape.shape)}")
        if not pose.shape[0] == shape.shape[0] == n:
            raise ValueError(
                f"pose, shape: expected {n} rows like the wrist rotation, got "
                f"{pose.shape[0]} and {shape.shape[0]}"
            )

    def _skin(
        self,
        root: torch.Tensor,
        pose: torch.Tensor,
        shape: torch.Tensor,
        transl: torch.Tensor | None = None,
        wrist: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Skinning with the wrist's rotation matrix ``root`` (N, 3, 3) and either ``transl``
        or the wrist joint's position ``wrist`` (N, 3)."""
        n = root.shape[0]
        if not torch.jit.is_tracing():  # (an export traces checked shapes)
            self._check(n, pose, shape)
        if self.use_pca:
            pose = pose @ self.hands_components + self.hands_mean
        v = self.num_vertices
        # coordinate-major vertices (N, 3, V)
        v_posed = self.v_template_t + (shape @ self.shapedirs_t.T).reshape(n, 3, v)
        joints = self.j_template + (shape @ self.j_shapedirs.T).reshape(n, NUM_JOINTS, 3)
        local = batch_rodrigues(pose.reshape(n * (NUM_JOINTS - 1), 3))
        rot = torch.cat([root.unsqueeze(1), local.reshape(n, NUM_JOINTS - 1, 3, 3)], dim=1)
        if self.posedirs_t is not None:
            eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
            feat = (rot[:, 1:] - eye).reshape(n, 135)
            v_posed = v_posed + (feat @ self.posedirs_t.T).reshape(n, 3, v)
        # kinematic chain, one batched step per tree level (wrist -> 5 proximal -> 5 middle ->
        # 5 distal joints): 3 matmuls instead of 15 keeps the exported graph small
        rel = joints - joints[:, self.parent_index]
        g_rot = [rot[:, :1]]
        g_pos = [joints[:, :1]]
        for level in self.levels:
            prev_rot, prev_pos = g_rot[-1], g_pos[-1]
            lv_rot = rot[:, level]
            lv_rel = rel[:, level].unsqueeze(-1)
            g_pos.append(prev_pos + (prev_rot @ lv_rel).squeeze(-1))
            g_rot.append(prev_rot @ lv_rot)
        world_rot = torch.cat(g_rot, dim=1)[:, self.level_order]  # (N, 16, 3, 3)
        offset = transl if wrist is None else wrist - joints[:, 0]
        world_pos = torch.cat(g_pos, dim=1)[:, self.level_order] + offset.unsqueeze(1)
        # A_j = G_j [I | -J_j], then the translation: the skinning transforms (N, 16, 3, 4)
        a_t = world_pos - (world_rot @ joints.unsqueeze(-1)).squeeze(-1)
        a = torch.cat([world_rot, a_t.unsqueeze(-1)], dim=-1).reshape(n, NUM_JOINTS, 12)
        # blend each vertex's transform with one (12, 16) x (16, V) matmul and apply it with a
        # product and a sum over (N, 3, 4, V) (one batched 3x3 matmul per vertex was the
        # slowest node of the exported graph)
        blend = torch.matmul(a.transpose(1, 2), self.lbs_weights_t).reshape(n, 3, 4, v)
        verts_t = (blend[:, :, :3] * v_posed.unsqueeze(1)).sum(2) + blend[:, :, 3]
        verts = verts_t.transpose(1, 2)
        stacked = torch.cat([world_pos, verts[:, self.tip_vertices]], dim=1)
        return verts, stacked[:, self.keypoint_source]
