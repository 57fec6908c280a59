"""Where a model's 3D error comes from, and what geometric fusion of the two views would give.

    python benchmarks/error_breakdown.py --model direg3d/assets/direg3d_default.pt \
        --data TEST --json benchmarks/results/error_breakdown.json

Per head (mono: every crop; stereo: every pair, in view a), mean keypoint errors in mm after
removing more and more of the global pose: none (MKPE), the wrist (root-relative), the centroid,
the centroid and the best scale, the centroid and the best rotation, all three (PA-MPJPE); the
angle of that best rotation; predicted / true hand size; the wrist's error along the axes of
the (first) camera; and the distance part, in that camera's frame: the error left after the best
scale about the camera centre (which moves every keypoint along its own ray, so it is the error
of a model with this one's rays and the true distance), the spread of log(predicted / true
centroid distance), that spread once the mono scale ambiguity (log true / mean hand size) is
taken out, and the mean angle between predicted and true rays; for mono, that last spread and
its mean in eight equal-count bins of the crop scale (box side / 128) and of the true distance.
For pairs, also fusions of the two mono predictions done in geometry rather than by the stereo
head: their mean in the rig frame, their triangulation (midpoint of the two cameras' rays
through each predicted keypoint), and the stereo head's wrist with its root-relative pose
averaged with the two mono ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from direg3d.geometry.metadata import SLICE_SCALE
from direg3d.geometry.stereo import triangulate_midpoints
from direg3d.handmodel import HandModel
from direg3d.handmodel.skeleton import hand_size
from direg3d.reports import emit_report
from direg3d.synth.dataset import SynthDataset
from direg3d.train.evaluate import (
    crop_t_rig_cam,
    load_predictor,
    prediction_to_rig,
    rig_to_crop_camera,
    rows_of,
    run_predictor,
    truth_rig,
)
from direg3d.train.metrics import errors_mm, procrustes_align, rotation_error_deg, summarise


def breakdown(pred: np.ndarray, gt: np.ndarray, t_rig_cam: np.ndarray, mean_size: float) -> dict:
    """Error parts of predictions (N, 21, 3) vs truth, rig frame, metres -> mm figures;
    ``mean_size`` (m) is the hand model's mean hand size (:func:`distance_parts`)."""

    def mean_mm(p: np.ndarray) -> float:
        return float(errors_mm(p, gt).mean())

    summary = summarise(pred, gt)  # MKPE, root-relative and PA as direg3d-eval reports them
    ratio = hand_size(pred) / hand_size(gt)
    wrist_cam = np.einsum("ni,nij->nj", pred[:, 0] - gt[:, 0], t_rig_cam[:, :3, :3])
    rot = rotation_error_deg(pred, gt)
    return {
        "count": int(len(pred)),
        "mkpe_mm": summary["mkpe_mm"],
        "wrist_relative_mm": summary["mpjpe_root_relative_mm"],
        "centroid_relative_mm": mean_mm(procrustes_align(pred, gt, scale=False, rotation=False)),
        "centroid_scale_mm": mean_mm(procrustes_align(pred, gt, rotation=False)),
        "centroid_rotation_mm": mean_mm(procrustes_align(pred, gt, scale=False)),
        "pa_mpjpe_mm": summary["pa_mpjpe_mm"],
        "rotation_error_deg": {"mean": float(rot.mean()), "median": float(np.median(rot))},
        "size_ratio": {"mean": float(ratio.mean()), "sd": float(ratio.std())},
        "wrist_error_camera_axes_mm": (1000 * np.abs(wrist_cam).mean(0)).round(2).tolist(),
        "distance": distance_parts(pred, gt, t_rig_cam, mean_size),
    }


def _log_distance(
    pc: np.ndarray, gc: np.ndarray, mean_size: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame keypoints (N, 21, 3) -> log(predicted / true centroid distance), log(true /
    mean hand size) and the true centroid distance (m), each (N,)."""
    true_d = np.linalg.norm(gc.mean(1), axis=1)
    log_d = np.log(np.linalg.norm(pc.mean(1), axis=1) / true_d)
    return log_d, np.log(hand_size(gc) / mean_size), true_d


def distance_parts(
    pred: np.ndarray, gt: np.ndarray, t_rig_cam: np.ndarray, mean_size: float
) -> dict:
    """How far off the hand's distance from the camera is, and what the rest would be.

    Parameters
    ----------
    pred, gt : np.ndarray
        (N, 21, 3) keypoints, rig frame, metres.
    t_rig_cam : np.ndarray
        (N, 4, 4) the camera each distance is measured from (camera -> rig).
    mean_size : float
        The hand model's mean hand size, metres (the size a mono crop's scale is read against).
    """
    pc, gc = rig_to_crop_camera(pred, t_rig_cam), rig_to_crop_camera(gt, t_rig_cam)
    k = (pc * gc).sum((1, 2)) / (pc * pc).sum((1, 2))  # least-squares scale along the rays
    log_d, log_s, true_d = _log_distance(pc, gc, mean_size)
    up = pc / np.linalg.norm(pc, axis=-1, keepdims=True)
    ug = gc / np.linalg.norm(gc, axis=-1, keepdims=True)
    ray = np.degrees(np.arccos(np.clip((up * ug).sum(-1), -1.0, 1.0)))
    return {
        "mkpe_true_distance_mm": float(errors_mm(pc * k[:, None, None], gc).mean()),
        "log_distance_ratio": {"mean": float(log_d.mean()), "sd": float(log_d.std())},
        "log_distance_ratio_sd_without_hand_size": float((log_d + log_s).std()),
        "corr_log_distance_ratio_true_size": float(np.corrcoef(log_d, log_s)[0, 1]),
        "ray_error_deg": {"mean": float(ray.mean()), "median": float(np.median(ray))},
        "mean_distance_m": float(true_d.mean()),
    }


def distance_bins(
    pred: np.ndarray,
    gt: np.ndarray,
    t_rig_cam: np.ndarray,
    mean_size: float,
    by: np.ndarray | str,
    bins: int = 8,
) -> list[dict]:
    """The distance error without the hand-size part (log predicted / true distance + log true /
    mean size), in equal-count bins of ``by`` (N,): its mean (a bias a parameterisation or a
    correction could remove) and SD (noise it could not) per bin.

    Parameters are those of :func:`distance_parts`, plus ``by`` (N,), float, the quantity to bin
    by (the crop scale, say), or ``"true_distance"`` for the true centroid distance (m). Returns
    one dict per bin: ``low``, ``high``, ``count``, ``mean``, ``sd``.
    """
    pc, gc = rig_to_crop_camera(pred, t_rig_cam), rig_to_crop_camera(gt, t_rig_cam)
    log_d, log_s, true_d = _log_distance(pc, gc, mean_size)
    e = log_d + log_s
    by = true_d if isinstance(by, str) and by == "true_distance" else np.asarray(by)
    edges = np.quantile(by, np.linspace(0, 1, bins + 1))
    which = np.clip(np.searchsorted(edges, by, side="right") - 1, 0, bins - 1)
    out = []
    for b in range(bins):
        m = which == b
        out.append(
            {
                "low": float(edges[b]),
                "high": float(edges[b + 1]),
                "count": int(m.sum()),
                "mean": float(e[m].mean()) if m.any() else float("nan"),
                "sd": float(e[m].std()) if m.any() else float("nan"),
            }
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="checkpoint .pt or .onnx")
    p.add_argument("--data", type=Path, required=True, help="direg3d-synth test set")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args()
    data = SynthDataset(a.data)
    crops, kv, rows, pkv = run_predictor(load_predictor(a.model), data)
    mono = prediction_to_rig(data, crops, kv)
    mean_size = HandModel.default().mean_hand_size()  # loaded once, for every head
    gt_mono, t_mono = truth_rig(data, crops), crop_t_rig_cam(data, crops)
    report = {
        "model": str(a.model),
        "data": str(a.data),
        "mono": breakdown(mono, gt_mono, t_mono, mean_size),
    }
    crop_scale = np.asarray(data["crop_meta"])[crops][:, SLICE_SCALE][:, 0]
    report["mono"]["distance_by_crop_scale"] = distance_bins(
        mono, gt_mono, t_mono, mean_size, crop_scale
    )
    report["mono"]["distance_by_true_distance_m"] = distance_bins(
        mono, gt_mono, t_mono, mean_size, "true_distance"
    )
    if len(rows):
        pc = np.asarray(data["pair_crops"])[rows]
        ma, mb = mono[rows_of(crops, pc[:, 0])], mono[rows_of(crops, pc[:, 1])]
        ta, tb = crop_t_rig_cam(data, pc[:, 0]), crop_t_rig_cam(data, pc[:, 1])
        gt = truth_rig(data, pc[:, 0])
        stereo = prediction_to_rig(data, pc[:, 0], pkv)
        rel_mean = (stereo - stereo[:, :1] + ma - ma[:, :1] + mb - mb[:, :1]) / 3
        fusions = {
            "stereo_head": stereo,
            "mean_of_mono_views": 0.5 * (ma + mb),
            "triangulated_mono_views": triangulate_midpoints(ta[:, :3, 3], ma, tb[:, :3, 3], mb),
            "stereo_wrist_mean_relative_pose": stereo[:, :1] + rel_mean,
        }
        report["stereo"] = {name: breakdown(f, gt, ta, mean_size) for name, f in fusions.items()}
    emit_report(report, a.json)


if __name__ == "__main__":
    main()
