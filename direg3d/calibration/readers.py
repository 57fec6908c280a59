"""Calibration readers: ``get_next()`` returns one feed dict or ``None`` (onnxruntime's protocol).

Each feed is a full runtime batch (4 crops, 2 stereo pairs when available), so the calibration
sees the activations the runtime produces, stereo heads included. Samples are stratified by
wrist distance, hand side and stereo/mono so that a small calibration set still covers near
and far hands of both sides.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import numpy as np

from direg3d.synth.dataset import SynthDataset


class CalibrationMethod(str, Enum):
    MINMAX = "minmax"
    ENTROPY = "entropy"
    PERCENTILE = "percentile"


def stratified_crops(data: SynthDataset, count: int, seed: int = 0) -> np.ndarray:
    """Crop indices (<= count), evenly over (distance quartile x side x stereo) strata."""
    rng = np.random.default_rng(seed)
    n = data.num_crops
    hand = np.asarray(data["crop_hand"])
    depth = np.asarray(data["hand_keypoints_rig"])[hand, 0, 2]
    edges = np.quantile(depth, [0.25, 0.5, 0.75]) if n else []
    dbin = np.digitize(depth, edges)
    side = np.asarray(data["crop_side"]).astype(int)
    in_pair = np.zeros(n, bool)
    pairs = np.asarray(data["pair_crops"])
    if len(pairs):
        in_pair[pairs.ravel()] = True
    stratum = dbin * 4 + side * 2 + in_pair
    groups = [rng.permutation(np.nonzero(stratum == s)[0]) for s in np.unique(stratum)]
    out = []
    i = 0
    while len(out) < min(count, n):
        for g in groups:
            if i < len(g) and len(out) < count:
                out.append(g[i])
        i += 1
    return np.array(out, dtype=np.int64)


class FeedReader:
    """onnxruntime's calibration protocol over a list of feed dicts (input name -> array)."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = feeds
        self._it = iter(self.feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = iter(self.feeds)

    def __len__(self) -> int:
        return len(self.feeds)


class SynthCalibrationReader(FeedReader):
    """Batches of 4 crops (2 stereo pairs where the data have them) from a synth data set."""

    def __init__(
        self,
        data: SynthDataset | str | Path,
        count: int = 256,
        seed: int = 0,
        stereo_only: bool = False,
    ) -> None:
        """``stereo_only`` keeps only 4-crop/2-pair feeds: the histogram methods (Entropy,
        Percentile) need every feed to have the same shapes."""
        self.data = data if isinstance(data, SynthDataset) else SynthDataset(data)
        chosen = set(stratified_crops(self.data, count, seed).tolist())
        pairs = np.asarray(self.data["pair_crops"])
        pair_rows = [r for r, (a, b) in enumerate(pairs) if a in chosen or b in chosen]
        singles = [c for c in chosen if not any(c in pairs[r] for r in pair_rows)]
        feeds = []
        for s in range(0, len(pair_rows), 2):
            rows = pair_rows[s : s + 2]
            if len(rows) < 2:
                break
            idx = np.array(
                [pairs[rows[0], 0], pairs[rows[0], 1], pairs[rows[1], 0], pairs[rows[1], 1]]
            )
            feeds.append(self._feed(idx, np.array([[0, 1], [2, 3]]), np.array(rows)))
        for s in range(0, 0 if stereo_only else len(singles) - 3, 4):
            feeds.append(
                self._feed(np.array(singles[s : s + 4]), np.zeros((0, 2), int), np.zeros(0, int))
            )
        super().__init__(feeds)

    def _feed(self, idx, local, rows) -> dict[str, np.ndarray]:
        d = self.data
        stereo = np.asarray(d["pair_stereo"])[rows] if len(rows) else np.zeros((0, 12))
        return {
            "crops": d["crop_image"][idx][:, None].copy(),
            "meta": np.asarray(d["crop_meta"])[idx].astype(np.float32),
            "pairs": np.asarray(local, np.int64).reshape(-1, 2),
            "stereo": stereo.astype(np.float32),
        }


class RecordedCropsReader(FeedReader):
    """Crops the runtime recorded (``HandTracker`` with ``record_crops``): an ``.npz`` with
    ``crops`` (M, 1, 128, 128) uint8 and ``meta`` (M, 28) float32; mono batches of 4."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        try:
            with np.load(path) as z:
                crops, meta = z["crops"], z["meta"]
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a recorded-crops file (crops, meta): {exc}") from None
        super().__init__([
            {
                "crops": crops[s : s + 4],
                "meta": meta[s : s + 4].astype(np.float32),
                "pairs": np.zeros((0, 2), np.int64),
                "stereo": np.zeros((0, 12), np.float32),
            }
            for s in range(0, len(crops) - 3, 4)
        ])  # fmt: skip
