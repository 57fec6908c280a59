"""From the detector's maps to boxes (NumPy only: the runtime decodes with this).

Per image and side, the best cell of that side's heatmap is the detection when its probability
reaches the threshold (a user has one hand of each side). Its centre is the cell's centre plus
the predicted offset, its square side ``SIZE_UNIT_PX x exp(size channel)``, both on the canvas.
Where the right and left detections of one image are the same box (IoU >= ``CROSS_SIDE_IOU``)
one hand fired both heatmaps: the likelier side is kept.
"""

from __future__ import annotations

import numpy as np

from direg3d.contract import DetectorContract

CROSS_SIDE_IOU = 0.6


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes (..., 4) and (..., 4) (x0, y0, x1, y1), broadcast."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    lo = np.maximum(a[..., :2], b[..., :2])
    hi = np.minimum(a[..., 2:], b[..., 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    area_a = np.prod(np.clip(a[..., 2:] - a[..., :2], 0, None), axis=-1)
    area_b = np.prod(np.clip(b[..., 2:] - b[..., :2], 0, None), axis=-1)
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


def decode(
    maps: np.ndarray, threshold: float, contract: DetectorContract | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """maps (N, 5, G, G) float32 -> (scores (N, 2) float64, boxes (N, 2, 4) canvas pixels).

    Slot j is side j (0 right, 1 left); a score below ``threshold`` (or suppressed as the same
    hand's other side) is 0 and its box NaN.
    """
    c = contract or DetectorContract()
    maps = np.asarray(maps, np.float32)
    n, _, g, _ = maps.shape
    logits = maps[:, :2].reshape(n, 2, g * g)
    best = logits.argmax(-1)  # (N, 2)
    top = np.take_along_axis(logits, best[..., None], -1)[..., 0].astype(np.float64)
    scores = 1.0 / (1.0 + np.exp(-top))
    iy, ix = np.divmod(best, g)
    rows = np.arange(n)[:, None]
    dx = maps[rows, 2, iy, ix]
    dy = maps[rows, 3, iy, ix]
    size = c.size_unit_px * np.exp(np.clip(maps[rows, 4, iy, ix], -4.0, 4.0))
    cx = (ix + 0.5 + dx) * c.stride - 0.5
    cy = (iy + 0.5 + dy) * c.stride - 0.5
    half = 0.5 * size
    boxes = np.stack([cx - half, cy - half, cx + half, cy + half], -1).astype(np.float64)
    keep = scores >= threshold
    both = keep.all(1) & (box_iou(boxes[:, 0], boxes[:, 1]) >= CROSS_SIDE_IOU)
    loser = np.where(scores[:, 0] >= scores[:, 1], 1, 0)
    keep[np.flatnonzero(both), loser[both]] = False
    scores = np.where(keep, scores, 0.0)
    boxes[~keep] = np.nan
    return scores, boxes
