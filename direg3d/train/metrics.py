"""Evaluation metrics (NumPy): MKPE, PCK/AUC, root-relative and Procrustes-aligned MPJPE, and
the mono scale floor. Errors in millimetres, keypoints in metres."""

from __future__ import annotations

import numpy as np

from direg3d.geometry.mirror import MIRROR_CAMERA
from direg3d.geometry.transforms import kabsch_rotations
from direg3d.handmodel.skeleton import hand_size

PCK_THRESHOLDS_MM = np.linspace(0.0, 50.0, 101)


def virtual_to_rig(
    points_v: np.ndarray, rotation: np.ndarray, left: np.ndarray, t_rig_cam: np.ndarray
) -> np.ndarray:
    """(N, K, 3) virtual-camera points -> rig frame (un-mirroring left hands)."""
    pc = np.einsum("nkj,nji->nki", points_v, rotation)  # R_vc^T p
    pc = np.where(left[:, None, None], pc @ MIRROR_CAMERA, pc)
    return np.einsum("nkj,nij->nki", pc, t_rig_cam[:, :3, :3]) + t_rig_cam[:, None, :3, 3]


def errors_mm(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(pred - gt, axis=-1)


def auc(err_mm: np.ndarray) -> float:
    pck = np.array([(err_mm <= t).mean() for t in PCK_THRESHOLDS_MM])
    return float(np.trapezoid(pck, PCK_THRESHOLDS_MM) / PCK_THRESHOLDS_MM[-1])


def pck_curve(err_mm: np.ndarray) -> np.ndarray:
    return np.array([(err_mm <= t).mean() for t in PCK_THRESHOLDS_MM])


def procrustes_align(
    pred: np.ndarray, gt: np.ndarray, scale: bool = True, rotation: bool = True
) -> np.ndarray:
    """Align each pred (N, K, 3) to gt: translation always (centroids), then the optimal rotation
    and/or scale (both by default: the similarity alignment of PA-MPJPE)."""
    mp, mg = pred.mean(1, keepdims=True), gt.mean(1, keepdims=True)
    p, g = pred - mp, gt - mg
    if rotation:
        p = np.einsum("nij,nkj->nki", kabsch_rotations(p, g), p)
    if scale:
        k = (p * g).sum((1, 2)) / (p**2).sum((1, 2))
        p = k[:, None, None] * p
    return p + mg


def rotation_error_deg(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Angle (N,) of the rotation that best aligns each centred pred (N, K, 3) to gt, degrees."""
    r = kabsch_rotations(pred - pred.mean(1, keepdims=True), gt - gt.mean(1, keepdims=True))
    cos = (np.trace(r, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def summarise(pred_rig: np.ndarray, gt_rig: np.ndarray) -> dict:
    err = errors_mm(pred_rig, gt_rig)
    rr = errors_mm(pred_rig - pred_rig[:, :1], gt_rig - gt_rig[:, :1])
    pa = errors_mm(procrustes_align(pred_rig, gt_rig), gt_rig)
    return {
        "count": int(pred_rig.shape[0]),
        "mkpe_mm": float(err.mean()),
        "auc_0_50": auc(err),
        "mpjpe_root_relative_mm": float(rr.mean()),
        "pa_mpjpe_mm": float(pa.mean()),
        "per_joint_mm": err.mean(0).round(2).tolist(),
        "median_mm": float(np.median(err)),
    }


def scale_floor_mm(gt_cam: np.ndarray, mean_size: float) -> float:
    """MKPE of an oracle that knows the hand in the image but assumes a mean-size hand: true
    camera-frame keypoints scaled about the camera centre by mean size / true size."""
    s = mean_size / hand_size(gt_cam)
    return float(errors_mm(gt_cam * s[:, None, None], gt_cam).mean())


def known_shape_correction(pred_cam: np.ndarray, gt_cam: np.ndarray) -> np.ndarray:
    """Predictions scaled about the camera centre by true size / predicted size."""
    return pred_cam * (hand_size(gt_cam) / hand_size(pred_cam))[:, None, None]


def known_shape_prior_correction(
    pred_cam: np.ndarray, gt_cam: np.ndarray, mean_size: float
) -> np.ndarray:
    """Predictions scaled about the camera centre by true size / mean size: the inverse of the
    floor oracle's assumption, for a model whose metric scale is the training prior's mean hand.
    Unlike :func:`known_shape_correction` it does not depend on the predicted bone lengths
    (which an uncertain regressor shortens)."""
    return pred_cam * (hand_size(gt_cam) / mean_size)[:, None, None]
