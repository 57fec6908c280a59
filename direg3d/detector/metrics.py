"""Detection figures against :class:`~direg3d.detector.targets.ImageLabels` (NumPy only).

Per image, detections are matched greedily by score to the labelled hands (either side) at IoU
>= 0.5. A detection matched to a required hand is a true positive (its side right or wrong: side
accuracy is its own figure); one matched to an ignored hand, or centred inside one's box, counts
neither way; any other is a false hand.

* ``recall_iou50``, ``precision_iou50``: at the operating threshold;
* ``ap50``: area under the precision-recall curve over all scores (all-point interpolation);
* ``side_accuracy``: of the true positives at the threshold, the share with the right side;
* ``false_hands_per_1000_empty_frames``: detections at the threshold in frames in which no
  camera sees any hand, per 1000 such frames (a frame is both cameras' images).
"""

from __future__ import annotations

import numpy as np

from direg3d.detector.decode import box_iou, decode
from direg3d.detector.frames import invert_affine, transform_boxes
from direg3d.detector.targets import ImageLabels

IOU_MATCH = 0.5


def match(
    scores: np.ndarray, boxes: np.ndarray, labels: ImageLabels
) -> tuple[np.ndarray, np.ndarray]:
    """Per detection slot (N, 2): outcome 1 true positive, 2 true positive of the wrong side, 0
    false hand, -1 neutral (an ignored hand) or no detection (score 0); and the labelled slot
    it matched (-1: none)."""
    n = len(labels)
    out = np.full((n, 2), -1, np.int8)
    matched = np.full((n, 2), -1, np.int8)
    for i in range(n):
        order = [j for j in np.argsort(-scores[i]) if scores[i, j] > 0]
        if not order:
            continue
        used = set()
        for j in order:
            best, best_iou = None, IOU_MATCH
            for g in range(2):
                if labels.side[i, g] < 0 or g in used:
                    continue
                iou = float(box_iou(boxes[i, j], labels.boxes_raw[i, g]))
                if iou >= best_iou:
                    best, best_iou = g, iou
            if best is not None:
                used.add(best)
                matched[i, j] = best
                if labels.required[i, best]:
                    out[i, j] = 1 if labels.side[i, best] == j else 2
                continue
            c = 0.5 * (boxes[i, j, :2] + boxes[i, j, 2:])
            inside_ignored = any(
                labels.side[i, g] >= 0
                and not labels.required[i, g]
                and (labels.boxes_raw[i, g, :2] <= c).all()
                and (c <= labels.boxes_raw[i, g, 2:]).all()
                for g in range(2)
            )
            out[i, j] = -1 if inside_ignored else 0
    return out, matched


def average_precision(scores: np.ndarray, outcome: np.ndarray, positives: int) -> float:
    """All-point interpolated AP of detections (scores, outcome 1/2 true, 0 false)."""
    keep = outcome >= 0
    s, o = scores[keep], outcome[keep]
    if positives == 0 or s.size == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    tp = np.cumsum(o[order] >= 1)
    fp = np.cumsum(o[order] == 0)
    recall = tp / positives
    precision = tp / np.maximum(tp + fp, 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.diff(np.concatenate([[0.0], recall]))
    return float((steps * envelope).sum())


def detection_report(
    scores: np.ndarray, boxes_raw: np.ndarray, labels: ImageLabels, threshold: float
) -> dict:
    """The figures above, from detections decoded at a low threshold (for AP) and cut at
    ``threshold``. ``scores`` (N, 2), ``boxes_raw`` (N, 2, 4) raw pixels, slot = side."""
    outcome, _ = match(scores, boxes_raw, labels)
    positives = int(labels.required.sum())
    above = scores >= threshold
    tp = int(((outcome >= 1) & above).sum())
    fp = int(((outcome == 0) & above).sum())
    right_side = int(((outcome == 1) & above).sum())
    empty = labels.empty_frame
    n_empty = len(np.unique(labels.frame[empty]))
    false_empty = int((above & empty[:, None]).sum())
    return {
        "threshold": threshold,
        "images": len(labels),
        "required_hands": positives,
        "ignored_hands": int(((labels.side >= 0) & ~labels.required).sum()),
        "true_positives": tp,
        "false_hands": fp,
        "recall_iou50": tp / positives if positives else None,
        "precision_iou50": tp / (tp + fp) if tp + fp else None,
        "ap50": average_precision(scores.reshape(-1), outcome.reshape(-1), positives),
        "side_accuracy": right_side / tp if tp else None,
        "empty_frames": n_empty,
        "false_hands_per_1000_empty_frames": 1000.0 * false_empty / n_empty if n_empty else None,
    }


def detections_to_arrays(detections, cameras: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """``Detection`` boxes of one frame -> (scores (K, 2), boxes (K, 2, 4)) by camera and side
    (the slots :func:`detection_report` takes)."""
    from direg3d.detector.targets import SIDE_NAMES

    scores = np.zeros((len(cameras), 2))
    boxes = np.full((len(cameras), 2, 4), np.nan)
    for d in detections:
        k, s = cameras.index(d.camera), SIDE_NAMES.index(d.side)
        scores[k, s], boxes[k, s] = d.score, d.box
    return scores, boxes


def decode_raw(maps: np.ndarray, affine: np.ndarray, threshold: float = 0.05):
    """Decode maps (N, 5, G, G) and take the boxes back to raw pixels through the canvases'
    affines (N, 2, 3): (scores (N, 2), boxes (N, 2, 4))."""
    scores, boxes = decode(maps, threshold)
    raw = np.full_like(boxes, np.nan)
    for i in range(len(boxes)):
        ok = scores[i] > 0
        if ok.any():
            raw[i, ok] = transform_boxes(boxes[i, ok], invert_affine(affine[i]))
    return scores, raw


def report_on(maps: np.ndarray, affine: np.ndarray, labels: ImageLabels, threshold: float) -> dict:
    """:func:`detection_report` of maps decoded at a low threshold (for AP)."""
    scores, raw = decode_raw(maps, affine)
    return detection_report(scores, raw, labels, threshold)


#: the tracker picks hands up from the detector's boxes: its threshold may admit at most this
#: many false hands per 1000 held-out frames without a hand
MAX_FALSE_PER_1000_EMPTY = 50.0


def choose_threshold(by_threshold: dict, max_false: float = MAX_FALSE_PER_1000_EMPTY) -> float:
    """The operating threshold from held-out figures ``{threshold: {recall_iou50,
    precision_iou50, false_hands_per_1000_empty_frames, ...}}``: of the thresholds that admit
    at most ``max_false`` false hands per 1000 empty frames (where measured), the one whose
    worse of recall and precision is best; none admitted: the highest."""

    def worse(r: dict) -> float:
        return min(r["recall_iou50"] or 0.0, r["precision_iou50"] or 0.0)

    def admitted(r: dict) -> bool:
        f = r.get("false_hands_per_1000_empty_frames")
        return f is None or f <= max_false

    ok = [k for k in by_threshold if admitted(by_threshold[k])]
    if not ok:
        return float(max(by_threshold, key=float))
    return float(max(ok, key=lambda k: (worse(by_threshold[k]), float(k))))


#: the thresholds a held-out set is scored at to choose one
THRESHOLDS = (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7)


def scores_by_threshold(
    scores: np.ndarray,
    boxes_raw: np.ndarray,
    labels: ImageLabels,
    thresholds: tuple[float, ...] = THRESHOLDS,
) -> dict:
    """:func:`detection_report`'s recall, precision, side accuracy and false hands per 1000
    empty frames at each of ``thresholds``."""
    keep = ("recall_iou50", "precision_iou50", "side_accuracy", "false_hands_per_1000_empty_frames")
    out = {}
    for th in thresholds:
        r = detection_report(scores, boxes_raw, labels, th)
        out[str(th)] = {k: r[k] for k in keep}
    return out
