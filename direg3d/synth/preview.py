"""Preview contact sheet: full frames with detector boxes and true keypoints, then crops.

The frames are regenerated from the data set's seed (shard 0 is a pure function of it), so the
preview shows exactly the first frames of the data set without storing raw frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from direg3d.handmodel import BONES, HandModel
from direg3d.synth.dataset import SynthConfig, make_frame

_COLOURS = {0: (60, 220, 60), 1: (60, 160, 255)}  # right: green, left: orange


def draw_skeleton(img: np.ndarray, pixels: np.ndarray, colour, visible=None, scale: float = 1.0):
    for b in BONES:
        a, c = pixels[b.parent] * scale, pixels[b.child] * scale
        if np.isfinite(a).all() and np.isfinite(c).all():
            cv2.line(
                img,
                tuple(np.round(a).astype(int)),
                tuple(np.round(c).astype(int)),
                colour,
                1,
                cv2.LINE_AA,
            )
    for k, p in enumerate(pixels * scale):
        if np.isfinite(p).all():
            filled = -1 if visible is None or visible[k] else 1
            cv2.circle(img, tuple(np.round(p).astype(int)), 2, colour, filled, cv2.LINE_AA)


def write_preview(root: Path, frames: int = 6, config: SynthConfig | None = None) -> Path:
    card = json.loads((root / "card.json").read_text()) if (root / "card.json").is_file() else {}
    config = config or SynthConfig(seed=int(card.get("seed", 0)))
    model = HandModel.default()
    rng = np.random.default_rng([config.seed, 0])
    rows, crops = [], []
    for _ in range(frames):
        fr = make_frame(rng, model, config)
        panels = []
        for k, (rc, view) in enumerate(zip(fr.scene.rig, fr.views, strict=True)):
            img = cv2.cvtColor(view.image, cv2.COLOR_GRAY2BGR)
            img = cv2.resize(img, (480, int(480 * img.shape[0] / img.shape[1])))
            s = 480 / view.image.shape[1]
            for _h, hand in enumerate(fr.scene.hands):
                pix, valid = rc.camera.project(rc.rig_to_camera(hand.keypoints))
                pix[~valid] = np.nan
                draw_skeleton(img, pix, _COLOURS[int(hand.side == "left")], scale=s)
            for c in fr.crops:
                if c["camera"] == k:
                    x0, y0, x1, y1 = (c["box"] * s).round().astype(int)
                    cv2.rectangle(img, (x0, y0), (x1, y1), (255, 0, 255), 1)
            panels.append(cv2.resize(img, (480, 360)))
        rows.append(np.concatenate(panels, axis=1))
        for c in fr.crops:
            crop = cv2.cvtColor(c["image"], cv2.COLOR_GRAY2BGR)
            draw_skeleton(crop, c["keypoints_2d"], _COLOURS[c["side"]], c["visibility"])
            crops.append(crop)
    sheet = np.concatenate(rows, axis=0)
    per_row = sheet.shape[1] // 128
    crops = crops[: per_row * 3]
    if crops:
        grid = np.zeros((128 * int(np.ceil(len(crops) / per_row)), sheet.shape[1], 3), np.uint8)
        for i, c in enumerate(crops):
            r, q = divmod(i, per_row)
            grid[r * 128 : (r + 1) * 128, q * 128 : (q + 1) * 128] = c
        sheet = np.concatenate([sheet, grid], axis=0)
    path = root / "preview.png"
    cv2.imwrite(str(path), sheet)
    return path
