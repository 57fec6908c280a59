"""The detector's view of a frame: the raw fisheye image shrunk and turned upright.

A frame of any size is scaled by ``s = min(S / w, S / h)`` (area resampling) onto a square
canvas of side ``S`` (top-left corner; the rest is black), then turned by the quarter turns that
bring the headset's "down" nearest to the canvas' "down" (:func:`quarter_turns`). A radial lens
turned about its axis makes the same image turned, so a camera mounted on its side (a Quest-3
class headset) gives the detector the same upright hands, left hands on the left, forearms from
below, as an upright one: within 45 degrees of upright whatever the roll (the synthetic rigs
cover every roll, so the network has seen the rest).

Each canvas comes with its affine ``A`` (2, 3): raw pixel ``(u, v)`` -> canvas pixel
``A @ (u, v, 1)``, pixel centres at integers in both. The same function makes the stored
training frames (``direg3d-synth --detector-frames``) and the runtime's input, so the network
sees the same pixels in both.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from direg3d.contract import DetectorContract

#: the square canvas' side in pixels: a 640x480 frame shrinks 4x, a 1280x1024 one 8x
DETECTOR_SIZE = DetectorContract().canvas_size

_ROTATE = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}


def quarter_turns(t_rig_cam: np.ndarray) -> int:
    """Clockwise quarter turns (0-3) that bring the rig's down (+y) nearest to image down.

    ``t_rig_cam``: (4, 4) or (3, 3) camera -> rig. The rig's down seen in the camera's image
    plane makes the angle psi with image +y (toward +x positive); turning the image clockwise by
    round(psi / 90 deg) quarters leaves at most 45 degrees.
    """
    r = np.asarray(t_rig_cam, np.float64)[:3, :3]
    down = r.T @ np.array([0.0, 1.0, 0.0])  # the rig's down in camera coordinates
    psi = math.atan2(down[0], down[1])
    return int(round(psi / (0.5 * math.pi))) % 4


def _shrunk_size(width: int, height: int, size: int) -> tuple[int, int]:
    """The frame's (width, height) on the canvas before turning."""
    s = min(size / width, size / height)
    return min(size, round(width * s)), min(size, round(height * s))


def turned_affine(a: np.ndarray, width: int, height: int, turns: int) -> np.ndarray:
    """(2, 3): the affine ``a`` (3, 3) onto a ``width`` x ``height`` image, followed by that
    image turned ``turns`` quarters clockwise (:func:`turn_image`)."""
    w, h = width, height
    for _ in range(turns % 4):  # clockwise: (x, y) -> (h - 1 - y, x)
        a = np.array([[0.0, -1.0, h - 1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ a
        w, h = h, w
    return a[:2]


def turn_image(image: np.ndarray, turns: int) -> np.ndarray:
    """``image`` turned ``turns`` quarters clockwise (itself for 0)."""
    return cv2.rotate(image, _ROTATE[turns % 4]) if turns % 4 else image


def canvas_affine(width: int, height: int, turns: int, size: int = DETECTOR_SIZE) -> np.ndarray:
    """(2, 3) raw pixels -> canvas pixels for a ``width`` x ``height`` frame turned ``turns``
    quarters clockwise (pixel centres at integers)."""
    nw, nh = _shrunk_size(width, height, size)
    sx, sy = nw / width, nh / height  # the resize's exact factors
    a = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
    return turned_affine(a, nw, nh, turns)


def detector_view(
    image: np.ndarray, turns: int = 0, size: int = DETECTOR_SIZE, out: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``image`` (h, w) uint8 -> (canvas (size, size) uint8, affine (2, 3) raw -> canvas).

    ``out``: a preallocated (size, size) uint8 canvas to fill.
    """
    canvas = fill_canvas(image, turns, size, out)
    return canvas, canvas_affine(image.shape[1], image.shape[0], turns, size)


def area_shrink(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``image`` (h, w) uint8 area-averaged down to (height, width), as one OpenCV area resize.

    OpenCV's area resize has a vectorised path for a factor of 2 alone and runs a factor of 4
    slower, so where both sides shrink by 4 (640x480 -> 160x120, 640x512 -> 160x128) it halves
    twice in float32 and rounds once, half to even, as the one resize does: the same grey
    levels, 0.14 -> 0.10 ms here (the 2-core AVX2 AMD EPYC). At 8x (1280x1024) the float32 copy
    costs what it saves; halving in uint8 would save 0.3 ms a camera there but rounds at every
    step (a pixel one grey level off; the Quest-3-like rig's detector AP50 0.003 lower)."""
    h, w = image.shape
    if w != 4 * width or h != 4 * height:
        return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    x = cv2.resize(image.astype(np.float32), (2 * width, 2 * height), interpolation=cv2.INTER_AREA)
    x = cv2.resize(x, (width, height), interpolation=cv2.INTER_AREA)
    return np.rint(x).astype(np.uint8)


def fill_canvas(
    image: np.ndarray, turns: int = 0, size: int = DETECTOR_SIZE, out: np.ndarray | None = None
) -> np.ndarray:
    """The canvas of :func:`detector_view` alone (the runtime, whose affines are fixed per
    camera, fills its preallocated batch with it every frame)."""
    if not isinstance(image, np.ndarray) or image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(
            f"image: expected a (h, w) uint8 array, got {getattr(image, 'dtype', type(image))} "
            f"of shape {getattr(image, 'shape', None)}"
        )
    nw, nh = _shrunk_size(image.shape[1], image.shape[0], size)
    small = turn_image(area_shrink(image, nw, nh), turns)
    if out is None:
        out = np.zeros((size, size), np.uint8)
    else:
        out[...] = 0
    out[: small.shape[0], : small.shape[1]] = small
    return out


def transform_boxes(boxes: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes (..., 4) x0, y0, x1, y1 through ``affine`` (2, 3): the box of the
    four mapped corners (exact for the quarter turns and scales used here)."""
    b = np.asarray(boxes, np.float64)
    xs = b[..., [0, 2, 2, 0]]
    ys = b[..., [1, 1, 3, 3]]
    u = affine[0, 0] * xs + affine[0, 1] * ys + affine[0, 2]
    v = affine[1, 0] * xs + affine[1, 1] * ys + affine[1, 2]
    return np.stack([u.min(-1), v.min(-1), u.max(-1), v.max(-1)], -1)


def invert_affine(affine: np.ndarray) -> np.ndarray:
    """The (2, 3) inverse of a (2, 3) affine."""
    full = np.vstack([affine, [0.0, 0.0, 1.0]])
    return np.linalg.inv(full)[:2]


class RebuiltCanvases:
    """A data set's detector canvases of side ``size`` made from its raw frames
    (``direg3d-synth --store-frames``) as they are read: indexed by frame like the stored
    ``frame_detector`` array (an int, a slice or an index array -> (..., K, S, S) uint8)."""

    def __init__(self, data, size: int) -> None:
        self.data, self.size = data, size
        self._turns = [[quarter_turns(t) for t in f] for f in np.asarray(data["frame_T_rig_cam"])]
        self._cams = np.asarray(data["frame_cameras"])
        self.shape = (*self._cams.shape[:2], size, size)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx) -> np.ndarray:
        rows = np.arange(self.shape[0])[idx]
        out = np.zeros((*np.shape(rows), *self.shape[1:]), np.uint8)
        flat = out.reshape(-1, *self.shape[1:])
        for i, f in enumerate(np.ravel(rows)):
            raw = np.asarray(self.data["frame_images"][int(f)])
            for k, cam in enumerate(self._cams[f]):
                image = np.ascontiguousarray(raw[k, : int(cam[9]), : int(cam[8])])
                fill_canvas(image, self._turns[f][k], self.size, flat[i, k])
        return out

    def affine(self) -> np.ndarray:
        """(F, K, 2, 3) raw pixels -> these canvases' pixels."""
        return np.stack([
            np.stack([canvas_affine(int(c[8]), int(c[9]), t, self.size)
                      for c, t in zip(cams, turns, strict=True)])
            for cams, turns in zip(self._cams, self._turns, strict=True)
        ])  # fmt: skip


def dataset_canvases(data, size: int):
    """(canvases (F, K, S, S) uint8, indexable by frame; affine (F, K, 2, 3) raw -> canvas) of
    a ``SynthDataset`` for a detector of canvas side ``size``: the stored ``frame_detector`` if
    it has that side, else made from the raw frames (so one held-out or test set serves
    detectors of any canvas); ``ValueError`` where neither is there."""
    stored = data["frame_detector"] if "frame_detector" in data.arrays else None
    if stored is not None and stored.shape[-1] == size:
        return stored, np.asarray(data["frame_detector_affine"])
    if "frame_images" not in data.arrays:
        have = f"canvases of side {stored.shape[-1]}" if stored is not None else "no canvases"
        raise ValueError(
            f"data {data.root}: {have} and no raw frames, a detector of canvas {size} needs "
            f"either; generate it with direg3d-synth --detector-frames --detector-size {size} "
            "(or --store-frames)"
        )
    rebuilt = RebuiltCanvases(data, size)
    return rebuilt, rebuilt.affine()
