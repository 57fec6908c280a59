"""The DIREG3D network (paper section 4): image backbone + metadata branch, FC fusion, heads.

Mono: crop (N, 1, 128, 128) and normalised metadata (N, 28) -> fused feature (N, F) ->
hand-model parameters (through the torch hand layer), a latent for the spiral mesh decoder,
and 21 keypoints with log-variance. Stereo: the fused features of a pair's two crops (from the
same backbone pass) and the normalised 12-D virtual-camera extrinsics -> stereo heads of the
same form. Every output is in the virtual camera frame of its crop (a stereo pair: of its first
crop), metres.

Output parameterisation (why): the wrist is predicted as (a z, b z, z) with z = 0.45 exp(c),
because in the virtual camera the hand is near the optical axis and depth is the uncertain,
multiplicative quantity; the global rotation as a continuous 6-D representation (Zhou et al.,
CVPR 2019) applied about the wrist (``HandLayer.forward_rotated``); the pose as an offset from
the model's mean pose.

Reported keypoints: the keypoint head and the hand layer predict the same 21 points two ways
(free 3D points, and the joints of a posed hand model); their errors are partly independent,
so what inference reports (``keypoints_reported``, the exported graph's ``keypoints``) is their
blend ``(1 - w) head + w layer`` with ``w = NetworkConfig.keypoints_param_weight``, chosen on
held-out frames (``benchmarks/ray_fusion_scale.py``). Training losses see both unblended.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from direg3d.handmodel import HandLayer, HandModel
from direg3d.model.backbone import create_backbone
from direg3d.model.keypoints2d import Keypoints2DHead
from direg3d.model.spiral import SpiralDecoder, spiral_indices

DEPTH_PRIOR_M = 0.45


def rotation_6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(N, 6) -> (N, 3, 3) by Gram-Schmidt on two columns (Zhou et al. 2019)."""
    a1, a2 = x[:, 0:3], x[:, 3:6]
    b1 = a1 / torch.sqrt((a1 * a1).sum(-1, keepdim=True) + 1e-8)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / torch.sqrt((a2 * a2).sum(-1, keepdim=True) + 1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the network (explicit arguments of :class:`Direg3dNet`)."""

    backbone: str = "resnet10_w16"
    meta_dim: int = 28
    stereo_dim: int = 12
    meta_hidden: int = 64
    fused: int = 256
    latent: int = 64
    decoder: bool = True
    # a 2D keypoint head on the backbone's maps (direg3d.model.keypoints2d): the crop pixels
    # whose rays refine the 3D keypoints (direg3d.geometry.ray_fusion)
    keypoints_2d: bool = False
    # weight of the hand layer's keypoints in the reported ones (module docstring): 0 reports
    # the keypoint head's alone; an inference setting, not trained
    keypoints_param_weight: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.keypoints_param_weight <= 1.0:
            raise ValueError(
                "keypoints_param_weight: expected a value in [0, 1], "
                f"got {self.keypoints_param_weight!r}"
            )


class HandHeads(nn.Module):
    """Feature (N, F) -> raw head outputs."""

    def __init__(self, in_dim: int, hidden: int, latent: int, num_shape: int) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True))
        self.rot = nn.Linear(hidden, 6)
        self.pose = nn.Linear(hidden, 45)
        self.shape = nn.Linear(hidden, num_shape)
        self.root = nn.Linear(hidden, 3)
        self.kp_root = nn.Linear(hidden, 3)
        self.kp_rel = nn.Linear(hidden, 20 * 3)
        self.logvar = nn.Linear(hidden, 21)
        self.latent = nn.Linear(hidden, latent)
        for layer in (self.pose, self.shape, self.kp_rel, self.logvar):
            nn.init.normal_(layer.weight, std=1e-3)
            nn.init.zeros_(layer.bias)
        with torch.no_grad():
            self.rot.bias.copy_(torch.tensor([1.0, 0, 0, 0, 1.0, 0]))

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        h = self.trunk(f)
        return {
            "rot6d": self.rot(h),
            "pose": self.pose(h),
            "shape": self.shape(h),
            "root": self.root(h),
            "kp_root": self.kp_root(h),
            "kp_rel": self.kp_rel(h),
            "logvar": self.logvar(h),
            "latent": self.latent(h),
        }


def _wrist(abc: torch.Tensor) -> torch.Tensor:
    z = DEPTH_PRIOR_M * torch.exp(abc[:, 2:3].clamp(-3.0, 3.0))
    return torch.cat([abc[:, 0:2] * z, z], dim=1)


class Direg3dNet(nn.Module):
    """DIREG3D. See the module docstring for inputs and outputs."""

    def __init__(self, hand_model: HandModel, config: NetworkConfig | None = None) -> None:
        super().__init__()
        config = config or NetworkConfig()
        self.config = config
        self.backbone = create_backbone(config.backbone)
        self.meta = nn.Sequential(
            nn.Linear(config.meta_dim, config.meta_hidden),
            nn.ReLU(inplace=True),
            nn.Linear(config.meta_hidden, config.meta_hidden),
            nn.ReLU(inplace=True),
        )
        self.fusion = nn.Sequential(
            nn.Linear(self.backbone.out_dim + config.meta_hidden, config.fused),
            nn.ReLU(inplace=True),
            nn.Linear(config.fused, config.fused),
            nn.ReLU(inplace=True),
        )
        self.layer = HandLayer(hand_model)
        # the mean hand's size (sum of its 20 bone lengths, metres): what a mono crop assumes
        self.mean_hand_size_m = float(hand_model.mean_hand_size())
        self.register_buffer(
            "pose_mean", torch.as_tensor(hand_model.hands_mean, dtype=torch.float32)
        )
        self.heads = HandHeads(config.fused, config.fused, config.latent, hand_model.num_shape)
        self.stereo_meta = nn.Sequential(nn.Linear(config.stereo_dim, 64), nn.ReLU(inplace=True))
        self.stereo_fusion = nn.Sequential(
            nn.Linear(2 * config.fused + 64, config.fused), nn.ReLU(inplace=True)
        )
        self.stereo_heads = HandHeads(
            config.fused, config.fused, config.latent, hand_model.num_shape
        )
        self.keypoints_2d = Keypoints2DHead(self.backbone.widths) if config.keypoints_2d else None
        self.decoder = None
        if config.decoder:
            idx = spiral_indices(hand_model.v_template, hand_model.faces)
            self.decoder = SpiralDecoder(idx, config.latent)

    # ---------------------------------------------------------------- parts
    def forward_features(self, crops: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        """crops (N, 1, 128, 128) float in [0, 1], meta (N, 28) normalised -> (N, fused)."""
        return self.forward_image(crops, meta)[0]

    def forward_image(
        self, crops: torch.Tensor, meta: torch.Tensor
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...] | None]:
        """One backbone pass: fused features (N, fused) and, with the 2D head, its keypoints
        (N, 21, 2) in crop pixels, their spread (N, 21) in pixels and its logits (N, 21, 1024)
        (else ``None``)."""
        image, maps = self.backbone(crops, return_maps=True)
        feats = self.fusion(torch.cat([image, self.meta(meta)], dim=1))
        kp2d = self.keypoints_2d(maps) if self.keypoints_2d is not None else None
        return feats, kp2d

    def forward_stereo_features(
        self, features: torch.Tensor, pairs: torch.Tensor, stereo: torch.Tensor
    ) -> torch.Tensor:
        """Pair features (P, fused) from the crops' features, pairs (P, 2) indices."""
        fa, fb = features[pairs[:, 0]], features[pairs[:, 1]]
        return self.stereo_fusion(torch.cat([fa, fb, self.stereo_meta(stereo)], dim=1))

    def forward_head(
        self,
        features: torch.Tensor,
        stereo: bool = False,
        with_decoder: bool = False,
        decoder_rows: int = 0,
    ) -> dict[str, torch.Tensor]:
        """Features -> keypoints, vertices, hand parameters (virtual camera frame).

        ``decoder_rows`` > 0 runs the mesh decoder (a training aid) on the first rows only,
        which is where most of a training step's head time goes otherwise.
        """
        # the heads, the hand layer and the decoder stay fp32 under bf16 autocast (training):
        # a wrist depth or a skinned vertex in bf16 would be off by millimetres
        with _full_precision(features):
            raw = (self.stereo_heads if stereo else self.heads)(features.float())
            return self.decode_head(raw, with_decoder, decoder_rows)

    def decode_head(
        self, raw: dict[str, torch.Tensor], with_decoder: bool = False, decoder_rows: int = 0
    ) -> dict[str, torch.Tensor]:
        """Raw head outputs (:class:`HandHeads`, N rows) -> the outputs of :meth:`forward_head`.

        It has no weights of its own (the hand layer's are shared), so the mono and the stereo
        heads' raw outputs can go through it as one batch (the exported graph does: one hand
        layer instead of two).
        """
        n = raw["rot6d"].shape[0]
        rot = rotation_6d_to_matrix(raw["rot6d"])
        pose = raw["pose"] + self.pose_mean
        shape = raw["shape"]
        wrist = _wrist(raw["root"])
        # the rotation about the wrist and the wrist's position go into the layer's joint
        # transforms, not onto its vertices
        verts, kps_param = self.layer.forward_rotated(rot, pose, shape, wrist)
        kp_wrist = _wrist(raw["kp_root"])
        rel = torch.cat(
            [torch.zeros_like(kp_wrist[:, None]), 0.1 * raw["kp_rel"].reshape(n, 20, 3)], 1
        )
        kps = rel + kp_wrist[:, None]
        w = self.config.keypoints_param_weight
        out = {
            "keypoints": kps,
            "keypoints_reported": kps if w == 0.0 else torch.lerp(kps, kps_param, w),
            "keypoints_param": kps_param,
            "vertices": verts,
            "logvar": raw["logvar"],
            "rotation": rot,
            "pose": pose,
            "shape": shape,
            "wrist": wrist,
        }
        if with_decoder and self.decoder is not None:
            k = decoder_rows if decoder_rows > 0 else n
            out["vertices_decoder"] = self.decoder(raw["latent"][:k]) + kp_wrist[:k, None]
        return out

    def forward(
        self,
        crops: torch.Tensor,
        meta: torch.Tensor,
        pairs: torch.Tensor,
        stereo: torch.Tensor,
        with_decoder: bool = False,
        decoder_rows: int = 0,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None]:
        """One backbone pass for all crops; stereo heads on the pairs' features.

        ``decoder_rows`` (training): the decoder runs on that many crops and half as many pairs.
        """
        feats, kp2d = self.forward_image(crops, meta)
        mono = self.forward_head(feats, with_decoder=with_decoder, decoder_rows=decoder_rows)
        if kp2d is not None:
            mono["keypoints_2d"], mono["keypoints_2d_spread"], mono["keypoints_2d_logits"] = kp2d
        pair_out = None
        if pairs.shape[0] > 0:
            pf = self.forward_stereo_features(feats, pairs, stereo)
            pair_out = self.forward_head(
                pf,
                stereo=True,
                with_decoder=with_decoder,
                decoder_rows=(decoder_rows + 1) // 2 if decoder_rows else 0,
            )
        return mono, pair_out


def _full_precision(t: torch.Tensor):
    """A context without autocast on the tensor's device (a no-op where none is active)."""
    return torch.autocast(device_type=t.device.type, enabled=False)
