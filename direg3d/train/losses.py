"""The paper's losses (section 4.3) plus a wrist-relative keypoint L1, each a function that is
zero at the ground truth.

Units: 3D terms in metres, 2D terms in crop pixels divided by the crop size (128), angles in
radians. ``LossWeights`` weights them; ``direg3d_losses`` returns every term for logging.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from direg3d.handmodel.skeleton import BONE_INDEX
from direg3d.train.projection import virtual_to_crop_pixels

_BONES = torch.as_tensor(BONE_INDEX, dtype=torch.long)
CROP = 128.0


def keypoint_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 over keypoints/vertices (N, K, 3), metres."""
    return (pred - target).abs().sum(-1).mean()


def root_relative_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 over keypoints (N, 21, 3) relative to each hand's wrist (keypoint 0), metres.

    Invariant to where the hand is: in a mono crop the wrist's depth is uncertain (angular, not
    metric, size), and under the absolute L1 alone a depth error of a few centimetres gives every
    keypoint the same gradient sign along z, which drowns the articulation's own signal.
    """
    return keypoint_l1(pred - pred[:, :1], target - target[:, :1])


def bone_vectors(kps: torch.Tensor) -> torch.Tensor:
    return kps[:, _BONES[:, 1]] - kps[:, _BONES[:, 0]]


def bone_length_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean |length error| over the 20 bones, metres."""
    lp = torch.linalg.vector_norm(bone_vectors(pred), dim=-1)
    lt = torch.linalg.vector_norm(bone_vectors(target), dim=-1)
    return (lp - lt).abs().mean()


def bone_angle_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean (1 - cos) between predicted and true bone directions."""
    bp, bt = bone_vectors(pred), bone_vectors(target)
    cos = (bp * bt).sum(-1) / (
        torch.linalg.vector_norm(bp, dim=-1) * torch.linalg.vector_norm(bt, dim=-1) + 1e-9
    )
    return (1.0 - cos).mean()


def variance_nll(pred: torch.Tensor, target: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """Laplace-style negative log-likelihood of each keypoint's 3D error e given its predicted
    scale sigma = exp(logvar / 2): e / sigma + log sigma, minus its minimum log(e) + 1 so the term
    is zero when sigma equals the error. The error is detached: this term calibrates the
    variance and does not reshape the keypoint loss."""
    err = torch.linalg.vector_norm(pred - target, dim=-1).detach() + 1e-4
    log_sigma = 0.5 * logvar
    return (err * torch.exp(-log_sigma) + log_sigma - torch.log(err) - 1.0).mean()


def regularisation(
    pose: torch.Tensor, shape: torch.Tensor, pose_mean: torch.Tensor
) -> torch.Tensor:
    """Squared magnitude of pose (about the mean pose) and shape coefficients."""
    return ((pose - pose_mean) ** 2).mean() + (shape**2).mean()


def projection_loss(
    points_virtual: torch.Tensor,
    meta_raw: torch.Tensor,
    target_px: torch.Tensor,
    visible: torch.Tensor,
) -> torch.Tensor:
    """L1 between projected keypoints and 2D labels (crop pixels / 128) on visible keypoints."""
    px = virtual_to_crop_pixels(points_virtual, meta_raw)
    err = (px - target_px).abs().sum(-1) / CROP
    w = visible.to(err.dtype)
    return (err * w).sum() / w.sum().clamp(min=1.0)


def keypoints_2d_head_loss(pred_px: torch.Tensor, target_px: torch.Tensor) -> torch.Tensor:
    """L1 (crop pixels / 128) of the 2D head's keypoints (N, 21, 2) on the keypoints whose label
    lies inside the crop (occluded ones too: the ray fusion uses every keypoint's pixel)."""
    inside = ((target_px >= 0) & (target_px < CROP)).all(-1).to(pred_px.dtype)
    err = (pred_px - target_px).abs().sum(-1) / CROP
    return (err * inside).sum() / inside.sum().clamp(min=1.0)


def keypoints_2d_heatmap_loss(logits: torch.Tensor, target_px: torch.Tensor) -> torch.Tensor:
    """Cross-entropy of the 2D head's cell distribution (logits (N, 21, G*G)) against a Gaussian
    of one cell's standard deviation around each label (crop pixels, (N, 21, 2)), minus that
    Gaussian's own entropy so that it is zero at the truth; labels outside the crop are masked.
    Dense supervision: the soft-argmax L1 alone learns where the mass is only slowly."""
    grid = int(round(logits.shape[-1] ** 0.5))
    cell = CROP / grid
    centres = (torch.arange(grid, dtype=logits.dtype, device=logits.device) + 0.5) * cell
    du = (centres[None, None, :] - target_px[..., 0:1]) / cell  # (N, 21, G) columns
    dv = (centres[None, None, :] - target_px[..., 1:2]) / cell  # rows
    g = torch.exp(-0.5 * (dv[..., :, None] ** 2 + du[..., None, :] ** 2)).flatten(2)
    g = g / g.sum(-1, keepdim=True).clamp(min=1e-12)
    logp = torch.log_softmax(logits, dim=-1)
    ce = -(g * logp).sum(-1) + (g * torch.log(g.clamp(min=1e-12))).sum(-1)  # KL(g || p)
    inside = ((target_px >= 0) & (target_px < CROP)).all(-1).to(ce.dtype)
    return (ce * inside).sum() / inside.sum().clamp(min=1.0)


def cross_view_loss(
    points_a: torch.Tensor,
    stereo_raw: torch.Tensor,
    meta_a: torch.Tensor,
    meta_b: torch.Tensor,
    target_a: torch.Tensor,
    target_b: torch.Tensor,
    vis_a: torch.Tensor,
    vis_b: torch.Tensor,
) -> torch.Tensor:
    """Stereo: keypoints in view a's virtual camera, reprojected into both crops."""
    r_ab = stereo_raw[:, :9].reshape(-1, 3, 3)
    t_ab = stereo_raw[:, 9:12]
    points_b = points_a @ r_ab.transpose(1, 2) + t_ab[:, None]
    return 0.5 * (
        projection_loss(points_a, meta_a, target_a, vis_a)
        + projection_loss(points_b, meta_b, target_b, vis_b)
    )


@dataclass(frozen=True)
class LossWeights:
    keypoints: float = 1.0
    keypoints_param: float = 1.0
    keypoints_relative: float = 1.0
    mesh_param: float = 0.5
    mesh_decoder: float = 0.5
    bone_length: float = 0.5
    bone_angle: float = 0.02
    variance: float = 0.002
    regularisation: float = 1e-4
    projection_2d: float = 0.05
    cross_view: float = 0.05
    mesh_consistency: float = 0.1
    keypoints_2d_head: float = 1.0  # networks with the 2D head only
    keypoints_2d_heatmap: float = 0.05

    def to_dict(self) -> dict:
        return asdict(self)


def direg3d_losses(
    out: dict[str, torch.Tensor],
    target: dict[str, torch.Tensor],
    weights: LossWeights,
    pose_mean: torch.Tensor,
    labels_3d: bool = True,
) -> dict[str, torch.Tensor]:
    """All terms for one head's outputs; ``total`` is their weighted sum.

    ``target``: keypoints (N, 21, 3), vertices (N, V, 3) (virtual frame), keypoints_2d (N, 21, 2),
    visibility (N, 21), meta_raw (N, 28). With ``labels_3d=False`` (fine-tuning from 2D labels)
    only the 2D and regularisation terms are used.
    """
    terms: dict[str, torch.Tensor] = {}
    k, kp = out["keypoints"], out["keypoints_param"]
    if labels_3d:
        terms["keypoints"] = keypoint_l1(k, target["keypoints"])
        terms["keypoints_param"] = keypoint_l1(kp, target["keypoints"])
        terms["keypoints_relative"] = root_relative_l1(k, target["keypoints"]) + root_relative_l1(
            kp, target["keypoints"]
        )
        terms["mesh_param"] = keypoint_l1(out["vertices"], target["vertices"])
        terms["bone_length"] = bone_length_loss(k, target["keypoints"]) + bone_length_loss(
            kp, target["keypoints"]
        )
        terms["bone_angle"] = bone_angle_loss(k, target["keypoints"]) + bone_angle_loss(
            kp, target["keypoints"]
        )
        terms["variance"] = variance_nll(k, target["keypoints"], out["logvar"])
        if "vertices_decoder" in out:
            rows = out["vertices_decoder"].shape[0]  # the decoder may run on the first rows only
            terms["mesh_decoder"] = keypoint_l1(out["vertices_decoder"], target["vertices"][:rows])
    terms["regularisation"] = regularisation(out["pose"], out["shape"], pose_mean)
    terms["projection_2d"] = projection_loss(
        k, target["meta_raw"], target["keypoints_2d"], target["visibility"]
    ) + projection_loss(kp, target["meta_raw"], target["keypoints_2d"], target["visibility"])
    if "keypoints_2d" in out:
        terms["keypoints_2d_head"] = keypoints_2d_head_loss(
            out["keypoints_2d"], target["keypoints_2d"]
        )
        if "keypoints_2d_logits" in out:
            terms["keypoints_2d_heatmap"] = keypoints_2d_heatmap_loss(
                out["keypoints_2d_logits"], target["keypoints_2d"]
            )
    if "vertices_decoder" in out:
        rows = out["vertices_decoder"].shape[0]
        terms["mesh_consistency"] = keypoint_l1(out["vertices"][:rows], out["vertices_decoder"])
    w = weights.to_dict()
    terms["total"] = sum(w[name] * value for name, value in terms.items())
    return terms
