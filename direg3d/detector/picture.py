"""A contact sheet of the detector at work: detector canvases (what the network sees, upright)
with the labelled hands (green: to find, grey: ignored) and the detections (magenta: right,
orange: left, with their scores)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from direg3d.detector.frames import transform_boxes
from direg3d.detector.targets import ImageLabels

_DETECTION = {0: (255, 0, 255), 1: (0, 160, 255)}


def draw_detections(
    canvases: np.ndarray,
    affines: np.ndarray,
    labels: ImageLabels,
    scores: np.ndarray,
    boxes_raw: np.ndarray,
    path: Path,
    columns: int = 6,
    zoom: int = 3,
) -> Path:
    """Write a PNG of canvases (N, S, S) uint8 with their labels and detections (raw pixels,
    mapped onto each canvas through its affine (N, 2, 3)); returns the path."""
    tiles = []
    for i in range(len(canvases)):
        img = cv2.cvtColor(canvases[i], cv2.COLOR_GRAY2BGR)
        img = cv2.resize(img, None, fx=zoom, fy=zoom, interpolation=cv2.INTER_LINEAR)
        for j in range(2):
            if labels.side[i, j] >= 0:
                b = transform_boxes(labels.boxes_raw[i, j], affines[i]) * zoom
                colour = (60, 220, 60) if labels.required[i, j] else (140, 140, 140)
                cv2.rectangle(img, _pt(b[:2]), _pt(b[2:]), colour, 1)
            if scores[i, j] > 0:
                b = transform_boxes(boxes_raw[i, j], affines[i]) * zoom
                cv2.rectangle(img, _pt(b[:2]), _pt(b[2:]), _DETECTION[j], 1)
                text = f"{'RL'[j]} {scores[i, j]:.2f}"
                cv2.putText(img, text, _pt(b[:2] + [0, -3]), 0, 0.4, _DETECTION[j], 1)
        tiles.append(img)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[r : r + columns], 1) for r in range(0, len(tiles), columns)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate(rows, 0))
    return path


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))
