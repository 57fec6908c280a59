"""What the detector must find: the labelled hands of each image, and the training targets.

A hand is a **required** detection in an image when at least ``GT_MIN_AREA_SHARE`` of the image's
pixels show its skin (120 pixels of a 640x480 frame, the least that gets a crop in the hand
model's training data, ``DetectorSimulation.min_pixels``); a hand seen less than that is
**ignored**: a detection of it is neither required nor false. Its box is the square of side
``BOX_PADDING`` x the longer side of the tight box of its visible pixels, centred on that box
(the box the hand model was trained on, without the simulation's jitter).

Image arrays (N images = frames x cameras, row ``frame * K + camera``): at most two hands per
image (one of each side), so labels are (N, 2, ...) with ``side`` -1 where a slot is empty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from direg3d.contract import DetectorContract
from direg3d.detector.frames import DETECTOR_SIZE, transform_boxes

_C = DetectorContract()
STRIDE, SIZE_UNIT_PX, NUM_MAP_CHANNELS = _C.stride, _C.size_unit_px, _C.map_channels
GT_MIN_AREA_SHARE = 120 / (640 * 480)
BOX_PADDING = _C.box_padding
SIDE_NAMES = ("right", "left")  # heatmap channel = side index (the data sets' hand_side)


def square_boxes(tight: np.ndarray, padding: float = BOX_PADDING) -> np.ndarray:
    """Tight boxes (..., 4) -> squares (..., 4) of side padding x the longer side, same centre."""
    t = np.asarray(tight, np.float64)
    c = 0.5 * (t[..., :2] + t[..., 2:])
    half = 0.5 * padding * np.max(t[..., 2:] - t[..., :2], axis=-1, keepdims=True)
    return np.concatenate([c - half, c + half], -1)


@dataclass(frozen=True)
class ImageLabels:
    """Labels of N images: ``boxes_raw`` (N, 2, 4) float64 square boxes in raw pixels (NaN in
    empty slots), ``boxes_canvas`` (N, 2, 4) the same on the detector's canvas, ``side`` (N, 2)
    int8 (0 right, 1 left, -1 empty), ``required`` (N, 2) bool, ``frame`` (N,) and ``camera``
    (N,) int32, ``empty_frame`` (N,) bool: no hand is seen at all in any camera of the frame."""

    boxes_raw: np.ndarray
    boxes_canvas: np.ndarray
    side: np.ndarray
    required: np.ndarray
    frame: np.ndarray
    camera: np.ndarray
    empty_frame: np.ndarray

    def __len__(self) -> int:
        return int(self.side.shape[0])

    def take(self, idx) -> ImageLabels:
        """The labels of images ``idx`` (an index array or a slice)."""
        return ImageLabels(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def image_labels(data) -> ImageLabels:
    """Labels of every image of a ``SynthDataset`` made with ``--detector-frames``."""
    if "frame_detector_affine" not in data.arrays:
        raise ValueError(
            f"data {data.root}: no detector frames; generate it with direg3d-synth --detector-frames"
        )
    affine = np.asarray(data["frame_detector_affine"])  # (F, K, 2, 3)
    f_n, k_n = affine.shape[:2]
    cams = np.asarray(data["frame_cameras"])
    area = cams[..., 8] * cams[..., 9]  # (F, K)
    n = f_n * k_n
    raw = np.full((n, 2, 4), np.nan)
    side = np.full((n, 2), -1, np.int8)
    required = np.zeros((n, 2), bool)
    seen = np.zeros(f_n, bool)
    hf = np.asarray(data["hand_frame"])
    hs = np.asarray(data["hand_side"])
    px = np.asarray(data["hand_visible_px"])
    tight = np.asarray(data["hand_box_visible"])
    for h in range(len(hf)):
        f, s = int(hf[h]), int(hs[h])
        for k in range(k_n):
            if px[h, k] <= 0:
                continue
            seen[f] = True
            row = f * k_n + k
            raw[row, s] = square_boxes(tight[h, k])
            side[row, s] = s
            required[row, s] = px[h, k] >= GT_MIN_AREA_SHARE * area[f, k]
    canvas = np.full_like(raw, np.nan)
    flat_aff = affine.reshape(n, 2, 3)
    for row in range(n):
        ok = side[row] >= 0
        if ok.any():
            canvas[row, ok] = transform_boxes(raw[row, ok], flat_aff[row])
    frames = np.repeat(np.arange(f_n, dtype=np.int32), k_n)
    return ImageLabels(
        raw,
        canvas,
        side,
        required,
        frames,
        np.tile(np.arange(k_n, dtype=np.int32), f_n),
        ~seen[frames],
    )


def labels_from_views(views, sides: list[str], cameras) -> ImageLabels:
    """Labels of one rendered frame's images (``RenderedView`` per camera, in rig order), from
    its hand masks; ``sides`` ("right" / "left") of the scene's hands; ``cameras`` the
    ``FisheyeCamera`` of each view. Canvas boxes are not filled (NaN)."""
    k_n = len(views)
    raw = np.full((k_n, 2, 4), np.nan)
    side = np.full((k_n, 2), -1, np.int8)
    required = np.zeros((k_n, 2), bool)
    for k, (view, cam) in enumerate(zip(views, cameras, strict=True)):
        for h, name in enumerate(sides):
            mask = view.hand_id == h
            count = int(mask.sum())
            if not count:
                continue
            s = SIDE_NAMES.index(name)
            cols = np.flatnonzero(mask.any(axis=0))
            rows = np.flatnonzero(mask.any(axis=1))
            tight = np.array([cols[0] - 0.5, rows[0] - 0.5, cols[-1] + 0.5, rows[-1] + 0.5])
            raw[k, s] = square_boxes(tight)
            side[k, s] = s
            required[k, s] = count >= GT_MIN_AREA_SHARE * cam.width * cam.height
    empty = np.full(k_n, not (side >= 0).any())
    return ImageLabels(
        raw, np.full_like(raw, np.nan), side, required, np.zeros(k_n, np.int32),
        np.arange(k_n, dtype=np.int32), empty,
    )  # fmt: skip


def concat_labels(parts: list[ImageLabels]) -> ImageLabels:
    """Labels of several image sets in one; frame numbers are made distinct per part."""
    frames, offset = [], 0
    for lab in parts:
        frames.append(lab.frame + offset)
        offset += int(lab.frame.max()) + 1 if len(lab.frame) else 0
    names = ("boxes_raw", "boxes_canvas", "side", "required")
    return ImageLabels(
        *(np.concatenate([getattr(lab, f) for lab in parts]) for f in names),
        np.concatenate(frames),
        np.concatenate([lab.camera for lab in parts]),
        np.concatenate([lab.empty_frame for lab in parts]),
    )


def target_maps(
    boxes: np.ndarray, side: np.ndarray, required: np.ndarray, size: int = DETECTOR_SIZE
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Training targets of B images from their canvas labels (B, 2, 4), (B, 2), (B, 2).

    Returns ``heat`` (B, 1, G, G) float32 (a Gaussian per required hand of either side, 1 at its
    centre cell), ``heat_weight`` (B, 1, G, G) float32 (0 over ignored hands: no loss there),
    ``reg`` (B, 4, G, G) float32 (side: 1 left, 0 right; offset x, y of the centre from the
    cell's centre in cells; log size) and ``reg_mask`` (B, 1, G, G) float32: 1 on the 3x3 cells
    around each centre cell (where a heatmap peak may fall while it is not yet sharp: the side
    and box are read from the peak's cell), a cell claimed by two hands going to the nearer
    centre.
    """
    g = size // STRIDE
    b_n = boxes.shape[0]
    heat = np.zeros((b_n, 1, g, g), np.float32)
    weight = np.ones((b_n, 1, g, g), np.float32)
    reg = np.zeros((b_n, NUM_MAP_CHANNELS - 1, g, g), np.float32)
    mask = np.zeros((b_n, 1, g, g), np.float32)
    near = np.full((g, g), np.inf)
    cell = (np.arange(g) + 0.5) * STRIDE - 0.5  # cell centres, canvas pixels
    grid = np.arange(g)
    for i in range(b_n):
        near[:] = np.inf
        for j in range(2):
            s = int(side[i, j])
            if s < 0:
                continue
            x0, y0, x1, y1 = boxes[i, j]
            if not required[i, j]:
                c0 = np.clip(np.floor([x0, y0]) // STRIDE, 0, g - 1).astype(int)
                c1 = np.clip(np.ceil([x1, y1]) // STRIDE, 0, g - 1).astype(int)
                weight[i, 0, c0[1] : c1[1] + 1, c0[0] : c1[0] + 1] = 0
                continue
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            side_px = max(x1 - x0, 1.0)
            ix = int(np.clip((cx + 0.5) // STRIDE, 0, g - 1))
            iy = int(np.clip((cy + 0.5) // STRIDE, 0, g - 1))
            sigma = max(0.5, 0.12 * side_px / STRIDE)
            gx = np.exp(-0.5 * ((grid - ix) / sigma) ** 2)
            gy = np.exp(-0.5 * ((grid - iy) / sigma) ** 2)
            heat[i, 0] = np.maximum(heat[i, 0], np.outer(gy, gx))
            heat[i, 0, iy, ix] = 1.0
            for yy in range(max(iy - 1, 0), min(iy + 2, g)):
                for xx in range(max(ix - 1, 0), min(ix + 2, g)):
                    d = (cx - cell[xx]) ** 2 + (cy - cell[yy]) ** 2
                    if d >= near[yy, xx]:
                        continue
                    near[yy, xx] = d
                    reg[i, 0, yy, xx] = float(s)
                    reg[i, 1, yy, xx] = (cx - cell[xx]) / STRIDE
                    reg[i, 2, yy, xx] = (cy - cell[yy]) / STRIDE
                    reg[i, 3, yy, xx] = np.log(side_px / SIZE_UNIT_PX)
                    mask[i, 0, yy, xx] = 1.0
    return heat, weight, reg, mask
