"""Detection boxes: arrays of shape (N, 4) holding x0, y0, x1, y1 in pixels of the raw image.

A box's edges are continuous pixel coordinates in OpenCV's convention (pixel centres at
integers). DIREG3D's crops are square; :func:`square_boxes` makes a detector's box square about
its centre before anything else uses it.
"""

from __future__ import annotations

import numpy as np

from direg3d.geometry._checks import check_last_dim

#: Side of the network's input crop in pixels (paper section 4: 128 x 128).
CROP_SIZE = 128


def check_boxes(boxes: np.ndarray, name: str = "boxes", square: bool = False) -> np.ndarray:
    """Validate boxes (N, 4) or (4,) and return them as float64 (N, 4).

    Raises ``ValueError`` naming ``name`` for a wrong shape, NaN/inf, a degenerate box
    (x1 <= x0 or y1 <= y0) or, with ``square=True``, a box whose sides differ.
    """
    boxes = check_last_dim(boxes, 4, name)
    if boxes.ndim == 1:
        boxes = boxes[None]
    if boxes.ndim != 2:
        raise ValueError(f"{name}: expected shape (N, 4) or (4,), got {boxes.shape}")
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    # One combined test on the hot path (NaN fails every comparison); details only on failure.
    ok = bool(np.all((w > 0) & (h > 0) & (w < np.inf) & (h < np.inf)))
    if ok and square:
        ok = bool(np.all(np.abs(w - h) <= 1e-6 * w))
    if not ok:
        _raise_box_error(boxes, w, h, name, square)
    return boxes


def _raise_box_error(boxes: np.ndarray, w: np.ndarray, h: np.ndarray, name: str, square: bool):
    finite = np.isfinite(boxes).all(axis=1)
    if not finite.all():
        bad = int(np.nonzero(~finite)[0][0])
        raise ValueError(f"{name}[{bad}]: expected finite x0, y0, x1, y1, got {boxes[bad]}")
    degenerate = (w <= 0) | (h <= 0)
    if degenerate.any():
        bad = int(np.nonzero(degenerate)[0][0])
        raise ValueError(
            f"{name}[{bad}]: expected x1 > x0 and y1 > y0 (a non-degenerate box), got "
            f"{boxes[bad].tolist()}"
        )
    bad = int(np.nonzero(np.abs(w - h) > 1e-6 * np.maximum(w, h))[0][0])
    raise ValueError(
        f"{name}[{bad}]: expected a square box (use square_boxes), got width {w[bad]} "
        f"and height {h[bad]}"
    )


def square_boxes(boxes: np.ndarray, scale: float | np.ndarray = 1.0) -> np.ndarray:
    """Square boxes (N, 4) about their centres with side ``scale * max(width, height)``
    (``scale`` a number or one per box, (N,))."""
    boxes = check_boxes(boxes)
    centre = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    half = 0.5 * scale * np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    return np.concatenate([centre - half[:, None], centre + half[:, None]], axis=1)


def box_centres(boxes: np.ndarray) -> np.ndarray:
    """Centres (N, 2) of boxes (N, 4), pixels."""
    return 0.5 * (boxes[:, :2] + boxes[:, 2:])


def crop_scales(boxes: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
    """Scale ratio s = box side / crop size, shape (N,) (metadata entry 5)."""
    return (boxes[:, 2] - boxes[:, 0]) / size


def boxes_from_points(pixels: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Tight boxes (N, 4) around point sets (N, P, 2); points with ``valid`` False are ignored.

    Rows without any valid point give NaN boxes.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if valid is None:
        valid = np.isfinite(pixels).all(axis=-1)
    lo = np.where(valid[..., None], pixels, np.inf).min(axis=1)
    hi = np.where(valid[..., None], pixels, -np.inf).max(axis=1)
    out = np.concatenate([lo, hi], axis=1)
    out[~valid.any(axis=1)] = np.nan
    return out
