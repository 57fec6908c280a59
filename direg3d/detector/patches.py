"""The verifier's view of a candidate box: an upright full-resolution patch, and its labels.

The detector finds hands on a canvas shrunk 4-8x, where most hands are 8-15 pixels: enough to
say "a hand is about here", too few to say which hand (its side) or where exactly its box is.
The verifier (``detector/verifier_network.py``) looks again at each candidate at the raw
frame's resolution: a ``PATCH_SIZE`` square patch of ``PATCH_CONTEXT`` x the candidate box
about its centre, cut from the raw frame (area resampling where it shrinks), then turned by
the camera's quarter turns (``frames.quarter_turns``), so that a camera mounted at any roll
gives the same upright patch, as the canvas does.

Each patch has its affine ``A`` (2, 3): raw pixel -> patch pixel (pixel centres at integers).
Its labels, from the hands' square boxes (``targets.square_boxes``): ``iou`` with the best
matching hand's box, that hand's ``side``, whether the hand is ``required``, and the box
``target``: the hand box's centre in the patch, relative to the patch centre in units of the
candidate box's side (x, y in the patch's upright frame), and log(hand box side / candidate
box side). The same functions cut the training patches (``direg3d-synth --verifier-patches``)
and the runtime's, so the network sees the same pixels in both.
"""

from __future__ import annotations

import cv2
import numpy as np

from direg3d.detector.decode import box_iou
from direg3d.detector.frames import turn_image, turned_affine

PATCH_SIZE = 64
#: patch side / candidate box side: the box and some of what surrounds it (forearm, other hand)
PATCH_CONTEXT = 1.6
#: smallest raw window cut (pixels): a patch never magnifies a box of fewer pixels than this
MIN_WINDOW_PX = 8


def _window(box: np.ndarray, context: float) -> tuple[int, int, int]:
    """The integer square window (x0, y0, side) of raw pixels a patch is made of."""
    bx0, by0, bx1, by1 = (float(v) for v in box)  # Python floats: a frame cuts up to 8
    side = max(max(bx1 - bx0, by1 - by0) * context, MIN_WINDOW_PX)
    n = int(round(side))
    x0 = int(round(0.5 * (bx0 + bx1) + 0.5 - 0.5 * n))
    y0 = int(round(0.5 * (by0 + by1) + 0.5 - 0.5 * n))
    return x0, y0, n


def patch_affine(
    box: np.ndarray, turns: int, size: int = PATCH_SIZE, context: float = PATCH_CONTEXT
) -> np.ndarray:
    """(2, 3) raw pixels -> patch pixels of the patch about ``box`` (x0, y0, x1, y1 raw px)."""
    x0, y0, n = _window(box, context)
    s = size / n
    a = np.array([[s, 0.0, (0.5 - x0) * s - 0.5], [0.0, s, (0.5 - y0) * s - 0.5], [0, 0, 1.0]])
    return turned_affine(a, size, size, turns)


def cut_patch(
    image: np.ndarray,
    box: np.ndarray,
    turns: int,
    size: int = PATCH_SIZE,
    context: float = PATCH_CONTEXT,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The (size, size) uint8 upright patch of ``image`` (h, w) uint8 about ``box`` (raw px),
    zero outside the image; ``out``: a preallocated patch to fill."""
    x0, y0, n = _window(box, context)
    h, w = image.shape
    ax, ay = max(x0, 0), max(y0, 0)
    bx, by = min(x0 + n, w), min(y0 + n, h)
    if (ax, ay, bx, by) == (x0, y0, x0 + n, y0 + n):
        win = image[y0 : y0 + n, x0 : x0 + n]  # inside the frame: no copy
    else:
        win = np.zeros((n, n), np.uint8)
        if bx > ax and by > ay:
            win[ay - y0 : by - y0, ax - x0 : bx - x0] = image[ay:by, ax:bx]
    interp = cv2.INTER_AREA if n > size else cv2.INTER_LINEAR
    patch = turn_image(cv2.resize(win, (size, size), interpolation=interp), turns)
    if out is None:
        return patch
    out[...] = patch
    return out


def box_targets(
    boxes: np.ndarray, hand_boxes: np.ndarray, affines: np.ndarray, size: int = PATCH_SIZE
) -> np.ndarray:
    """(M, 3) float32: each hand box (M, 4, raw px; NaN: none) seen in the patch of its
    candidate box (M, 4; affines (M, 2, 3)): its centre's offset from the patch centre in
    candidate box sides (x, y in the patch's upright frame), and log(side ratio). The offset is
    from the patch centre, what the network sees, not from the box centre (the window's
    rounding puts them up to half a raw pixel apart). NaN rows where there is no hand box."""
    boxes = np.asarray(boxes, np.float64)
    hand_boxes = np.asarray(hand_boxes, np.float64)
    c = 0.5 * (hand_boxes[:, :2] + hand_boxes[:, 2:])
    pc = np.einsum("mij,mj->mi", affines[:, :, :2], c) + affines[:, :, 2]
    side = np.max(boxes[:, 2:] - boxes[:, :2], axis=1)
    hand_side = np.max(hand_boxes[:, 2:] - hand_boxes[:, :2], axis=1)
    box_px = side * np.hypot(affines[:, 0, 0], affines[:, 0, 1])  # box side in patch pixels
    d = (pc - 0.5 * (size - 1)) / box_px[:, None]
    return np.concatenate([d, np.log(hand_side / side)[:, None]], 1).astype(np.float32)


def refined_boxes(
    boxes: np.ndarray, outputs: np.ndarray, affines: np.ndarray, size: int = PATCH_SIZE
) -> np.ndarray:
    """Candidate boxes (M, 4 raw px) moved by the verifier's box outputs (M, 3: the
    :func:`box_targets` of its patches (affines (M, 2, 3))): (M, 4) square raw-pixel boxes
    (the log side ratio clipped to +-1)."""
    boxes = np.asarray(boxes, np.float64)
    out = np.asarray(outputs, np.float64)
    side = np.max(boxes[:, 2:] - boxes[:, :2], axis=1)
    box_px = side * np.hypot(affines[:, 0, 0], affines[:, 0, 1])
    pc = 0.5 * (size - 1) + out[:, :2] * box_px[:, None]
    lin = affines[:, :, :2]
    raw = np.einsum("mij,mj->mi", np.linalg.inv(lin), pc - affines[:, :, 2])
    half = 0.5 * side * np.exp(np.clip(out[:, 2], -1.0, 1.0))
    return np.concatenate([raw - half[:, None], raw + half[:, None]], 1)


def match_hands(boxes: np.ndarray, hand_boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For candidate boxes (M, 4) and one image's hand boxes (2, 4; NaN: no hand of that side),
    the best IoU (M,) and the matching side (M,) int8 (-1 where no hand overlaps)."""
    m = len(boxes)
    iou = np.zeros((m, hand_boxes.shape[0]))
    for s in range(hand_boxes.shape[0]):
        if np.isfinite(hand_boxes[s]).all():
            iou[:, s] = box_iou(boxes, hand_boxes[s][None])
    if not m:
        return np.zeros(0), np.zeros(0, np.int8)
    best = iou.argmax(1)
    top = iou[np.arange(m), best]
    return top, np.where(top > 0, best, -1).astype(np.int8)


def jittered_boxes(
    rng: np.random.Generator, box: np.ndarray, n: int, scale_sd: float = 0.2, centre_sd: float = 0.1
) -> np.ndarray:
    """``n`` square boxes about a hand box (4,): log side + N(0, scale_sd), centre +
    N(0, centre_sd) x side (the detector's box errors, somewhat wider)."""
    c = 0.5 * (box[:2] + box[2:])
    side = float(np.max(box[2:] - box[:2]))
    s = side * np.exp(rng.normal(0, scale_sd, n))
    cc = c + rng.normal(0, centre_sd, (n, 2)) * side
    return np.concatenate([cc - 0.5 * s[:, None], cc + 0.5 * s[:, None]], 1)


def random_boxes(
    rng: np.random.Generator, width: int, height: int, n: int, near: np.ndarray | None = None
) -> np.ndarray:
    """``n`` square boxes of hand-like sizes (1/24 to 1/3 of the frame's width): anywhere in
    the frame, or (``near``: a hand box) beside it, 0.7-1.6 of its side away (a forearm, the
    other hand, the clutter next to a hand)."""
    side = width * np.exp(rng.uniform(np.log(1 / 24), np.log(1 / 3), n))
    if near is None:
        c = np.stack([rng.uniform(0, width, n), rng.uniform(0, height, n)], 1)
    else:
        hs = float(np.max(near[2:] - near[:2]))
        side = hs * np.exp(rng.normal(0, 0.3, n))
        ang = rng.uniform(0, 2 * np.pi, n)
        r = hs * rng.uniform(0.7, 1.6, n)
        c = 0.5 * (near[:2] + near[2:]) + np.stack([np.cos(ang), np.sin(ang)], 1) * r[:, None]
    return np.concatenate([c - 0.5 * side[:, None], c + 0.5 * side[:, None]], 1)
