"""From the detector's maps to boxes (NumPy only: the runtime decodes with this).

Per image, the hand heatmap's local maxima (3x3) that reach the threshold are the candidates,
best first; a candidate whose box overlaps a better one's at IoU >= ``SAME_HAND_IOU`` is the same
hand and is dropped; at most two remain (a user has one hand of each side). A candidate's centre
is its cell's centre plus the predicted offset, its square side ``SIZE_UNIT_PX x exp(size
channel)``, both on the canvas; its probability of being a left hand is read at its cell.

Sides: one hand takes its likelier side. Two hands are one right and one left: of the two ways
to assign them, the one with the larger score-weighted log-likelihood of the side channel is
taken, so a confident hand can settle the side of a doubtful one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from direg3d.contract import DetectorContract

SAME_HAND_IOU = 0.6
#: heatmap peaks considered per image
MAX_CANDIDATES = 4


def _areas(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(intersection, area of a, area of b) of boxes (..., 4) (x0, y0, x1, y1), broadcast."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape == b.shape == (4,):  # one pair, as the tracker asks many times a frame
        pair = _pair_areas(*a.tolist(), *b.tolist())
        if pair is not None:
            return pair
    lo = np.maximum(a[..., :2], b[..., :2])
    hi = np.minimum(a[..., 2:], b[..., 2:])
    wh = np.maximum(hi - lo, 0.0)
    da = np.maximum(a[..., 2:] - a[..., :2], 0.0)
    db = np.maximum(b[..., 2:] - b[..., :2], 0.0)
    return wh[..., 0] * wh[..., 1], da[..., 0] * da[..., 1], db[..., 0] * db[..., 1]


def _pair_areas(ax0, ay0, ax1, ay1, bx0, by0, bx1, by1):
    """:func:`_areas` of two boxes in Python floats (the same IEEE arithmetic, without NumPy's
    per-call cost); None where a coordinate is NaN (NumPy's NaN rules then apply)."""
    if math.isnan(ax0 + ay0 + ax1 + ay1 + bx0 + by0 + bx1 + by1):
        return None
    iw = max(min(ax1, bx1) - max(ax0, bx0), 0.0)
    ih = max(min(ay1, by1) - max(ay0, by0), 0.0)
    area_a = max(ax1 - ax0, 0.0) * max(ay1 - ay0, 0.0)
    area_b = max(bx1 - bx0, 0.0) * max(by1 - by0, 0.0)
    return np.float64(iw * ih), np.float64(area_a), np.float64(area_b)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes (..., 4) and (..., 4) (x0, y0, x1, y1), broadcast."""
    inter, area_a, area_b = _areas(a, b)
    return inter / np.maximum(area_a + area_b - inter, 1e-12)


def box_cover(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The share of each box ``a``'s area that lies inside ``b`` (..., 4), broadcast; 0 for an
    empty ``a``."""
    inter, area_a, _ = _areas(a, b)
    return np.where(area_a > 0, inter / np.maximum(area_a, 1e-12), 0.0)


def sigmoid(x) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))


def logit(p, clip: float) -> np.ndarray:
    """The inverse of :func:`sigmoid` of probabilities ``p`` (kept within 1e-6 of 0 and 1),
    clipped to +-``clip``."""
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.clip(np.log(p / (1 - p)), -clip, clip)


def distinct(boxes: np.ndarray, order) -> list[int]:
    """The boxes (K, 4), taken in ``order`` (best first), that are not the same hand again: a
    box overlapping an already kept one at IoU >= ``SAME_HAND_IOU`` is dropped."""
    order = [int(k) for k in order]
    if len(order) < 2:
        return order
    b = np.asarray(boxes, np.float64)
    kept: list[int] = []
    for k in order:
        if all(box_iou(b[k], b[j]) < SAME_HAND_IOU for j in kept):  # one pair: Python floats
            kept.append(k)
    return kept


def _log_p(p: float) -> float:
    return float(np.log(min(max(p, 1e-6), 1.0 - 1e-6)))


def peaks(heat: np.ndarray) -> np.ndarray:
    """(N, G, G) logits -> (N, G, G) bool: cells no lower than any of their 8 neighbours."""
    n, g, _ = heat.shape
    pad = np.full((n, g + 2, g + 2), -np.inf, np.float32)
    pad[:, 1:-1, 1:-1] = heat
    top = np.full_like(heat, -np.inf)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy != 1 or dx != 1:
                np.maximum(top, pad[:, dy : dy + g, dx : dx + g], out=top)
    return heat >= top


@dataclass(frozen=True)
class Candidates:
    """One image's hand candidates, best first, after same-hand suppression: ``score`` (K,)
    probabilities, ``p_left`` (K,) probabilities of a left hand, ``box`` (K, 4) canvas pixels
    (or raw pixels, once mapped back). K <= ``MAX_CANDIDATES``."""

    score: np.ndarray
    p_left: np.ndarray
    box: np.ndarray

    def __len__(self) -> int:
        return int(self.score.shape[0])


def candidates(
    maps: np.ndarray, threshold: float, contract: DetectorContract | None = None
) -> list[Candidates]:
    """maps (N, 5, G, G) float32 -> the candidates of each image whose score is >= threshold."""
    c = contract or DetectorContract()
    maps = np.asarray(maps, np.float32)
    n, _, g, _ = maps.shape
    heat = maps[:, 0]
    floor = float(np.log(threshold / (1.0 - threshold)))
    cand = peaks(heat) & (heat >= floor)
    none = Candidates(np.zeros(0), np.zeros(0), np.zeros((0, 4)))
    out = [none] * n
    for i in np.flatnonzero(cand.any((1, 2))):
        flat = np.flatnonzero(cand[i])
        flat = flat[np.argsort(-heat[i].reshape(-1)[flat], kind="stable")][:MAX_CANDIDATES]
        iy, ix = np.divmod(flat, g)
        m = maps[i, :, iy, ix]  # (K, 5)
        size = c.size_unit_px * np.exp(np.clip(m[:, 4], -4.0, 4.0))
        cx = (ix + 0.5 + m[:, 2]) * c.stride - 0.5
        cy = (iy + 0.5 + m[:, 3]) * c.stride - 0.5
        half = 0.5 * size
        cb = np.stack([cx - half, cy - half, cx + half, cy + half], -1).astype(np.float64)
        kept = distinct(cb, range(len(flat)))
        out[i] = Candidates(sigmoid(m[kept, 0]), sigmoid(m[kept, 1]), cb[kept])
    return out


def assign_sides(cand: Candidates, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The image's hands from its candidates: the (at most) two best with score >= threshold,
    sides as the module says. Returns (scores (2,), boxes (2, 4)), slot = side (0 right, 1
    left); an empty slot has score 0 and a NaN box."""
    scores = np.zeros(2)
    boxes = np.full((2, 4), np.nan)
    order = [k for k in np.argsort(-cand.score, kind="stable") if cand.score[k] >= threshold][:2]
    if not order:
        return scores, boxes
    s, p_left = cand.score[order], cand.p_left[order]
    if len(order) == 1:
        sides = [int(p_left[0] >= 0.5)]
    else:
        a_right = s[0] * _log_p(1 - p_left[0]) + s[1] * _log_p(p_left[1])
        a_left = s[0] * _log_p(p_left[0]) + s[1] * _log_p(1 - p_left[1])
        sides = [0, 1] if a_right >= a_left else [1, 0]
    scores[sides] = s
    boxes[sides] = cand.box[order]
    return scores, boxes


def decode(
    maps: np.ndarray, threshold: float, contract: DetectorContract | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """maps (N, 5, G, G) float32 -> (scores (N, 2) float64, boxes (N, 2, 4) canvas pixels):
    each image's :func:`candidates` through :func:`assign_sides`.

    Slot j is side j (0 right, 1 left); an empty slot has score 0 and a NaN box.
    """
    return stack_hands([assign_sides(c, threshold) for c in candidates(maps, threshold, contract)])


def stack_hands(found: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Images' :func:`assign_sides` results -> (scores (N, 2), boxes (N, 2, 4))."""
    if not found:
        return np.zeros((0, 2)), np.zeros((0, 2, 4))
    return np.stack([f[0] for f in found]), np.stack([f[1] for f in found])
